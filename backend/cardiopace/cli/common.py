"""What the command groups share: the parser class, the user error, JSON output."""

from __future__ import annotations

import argparse
import json
import math
from collections.abc import Callable, Sequence
from typing import Any, NoReturn

__all__ = ["CliError", "Parser", "emit", "json_safe"]


class CliError(Exception):
    """A user error: printed as one line, exit status 2."""


class Parser(argparse.ArgumentParser):
    """argparse with one-line errors (the usage is in ``--help``).

    Parameters
    ----------
    hand_over : callable, optional
        For a subcommand whose options another module's parser reads:
        ``hand_over(arguments)`` is called with the subcommand's arguments as given and
        returns the exit status. The namespace gets ``func`` to call it.
    hand_over_on : str, optional
        With ``hand_over``: hand the arguments over only when this option is among them,
        and parse them here otherwise.
    joined : sequence of str
        Options whose value may start with ``-`` (``--model -0.97,0.11,...``): a value that
        starts like a negative number is joined to its option (``--model=-0.97,...``), which
        argparse would otherwise take for an option.
    **kwargs
        Those of :class:`argparse.ArgumentParser`.
    """

    def __init__(
        self,
        *args: Any,
        hand_over: Callable[[list[str]], int] | None = None,
        hand_over_on: str | None = None,
        joined: Sequence[str] = (),
        **kwargs: Any,
    ) -> None:
        super().__init__(*args, **kwargs)
        self._hand_over = hand_over
        self._hand_over_on = hand_over_on
        self._joined = tuple(joined)

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{self.prog}: error: {message} (see --help)\n")

    def parse_known_args(  # type: ignore[override]
        self, args: Sequence[str] | None = None, namespace: argparse.Namespace | None = None
    ) -> tuple[argparse.Namespace, list[str]]:
        """Parse, or hand the arguments over (see the class's parameters)."""
        if args is not None and self._hands_over(args):
            hand_over = self._hand_over
            assert hand_over is not None
            ns = namespace if namespace is not None else argparse.Namespace()
            ns.handed_over = list(args)
            ns.func = lambda a: hand_over(a.handed_over)
            return ns, []
        if args is not None and self._joined:
            args = _join_negative_values(args, self._joined)
        return super().parse_known_args(args, namespace)

    def _hands_over(self, args: Sequence[str]) -> bool:
        """Whether these arguments go to ``hand_over`` (see the class's parameters)."""
        if self._hand_over is None:
            return False
        if self._hand_over_on is None:
            return True
        probe = argparse.ArgumentParser(add_help=False, allow_abbrev=False)
        probe.add_argument(self._hand_over_on, dest="given", nargs="?", const="")
        seen, _ = probe.parse_known_args(args)
        return seen.given is not None


def _join_negative_values(args: Sequence[str], options: tuple[str, ...]) -> list[str]:
    """``--model -0.97,...`` as ``--model=-0.97,...`` for each of ``options``."""
    out: list[str] = []
    it = iter(args)
    for a in it:
        if a in options:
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


def json_safe(obj: Any) -> Any:
    """Replace NaN and infinities (not JSON) by None, recursively."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: json_safe(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [json_safe(v) for v in obj]
    return obj


def emit(obj: dict[str, Any], as_json: bool, text: str) -> None:
    """Print ``obj`` as JSON with ``as_json``, else ``text``."""
    if as_json:
        print(json.dumps(json_safe(obj), indent=2, allow_nan=False))
    else:
        print(text)
