"""Tokens out of the server's logs: a logging filter for uvicorn's access and error logs.

Three kinds of token travel in URLs, because a browser cannot set a header on a WebSocket
handshake and a cue screen or phone is opened from a link or QR code: ``?token=`` on the
WebSockets (a share token ``cps_...``, a device token ``cpd_...`` or a clinician's JWT), and
the path segment of the pages ``/cue/{share token}`` and ``/sensor/{device token}``. uvicorn
writes every request's path and query to its access log (``uvicorn.access``) and every
WebSocket handshake's to its error log (``uvicorn.error``); whoever reads the logs could
then open the cue screen, feed data as the device or act as the clinician.

:class:`TokenRedactingFilter` rewrites a record's message and arguments before any handler
formats them: the value of a ``token`` (or ``access_token``) query parameter, the segment
after ``/cue/`` and ``/sensor/``, and any stray share, device or JWT token become
``[redacted]``. The rest of the line (client, method, path, status) is kept.
:func:`uvicorn_log_config` is uvicorn's own logging configuration with the filter on both
loggers; ``cardiopace serve`` runs uvicorn with it.

Examples
--------
>>> redact_tokens("GET /ws/cues?token=cps_abcdefghijkl&x=1")
'GET /ws/cues?token=[redacted]&x=1'
>>> redact_tokens("/cue/cps_abcdefghijkl")
'/cue/[redacted]'
"""

from __future__ import annotations

import copy
import logging
import re
from collections.abc import Mapping
from typing import Any

__all__ = [
    "REDACTED",
    "REDACTED_LOGGERS",
    "TokenRedactingFilter",
    "install_token_redaction",
    "redact_tokens",
    "uvicorn_log_config",
]

REDACTED = "[redacted]"
"""What a token is replaced with."""
REDACTED_LOGGERS = ("uvicorn.access", "uvicorn.error")
"""The loggers that see request paths: uvicorn's access log, and its error log (handshakes)."""

_PATTERNS = (
    # ?token=... / &access_token=...: up to the next parameter, fragment, space or quote
    re.compile(r"(?i)([?&](?:access_)?token=)[^&#\s\"']+"),
    # the page paths that carry a token as their last segment
    re.compile(r"(/(?:cue|sensor)/)[^/?#\s\"']+"),
    # anything else that looks like one of our tokens (a share or device token, a JWT)
    re.compile(r"()\bcp[sd]_[A-Za-z0-9_-]{8,}"),
    re.compile(r"()\beyJ[A-Za-z0-9_-]*\.[A-Za-z0-9_-]+\.[A-Za-z0-9_-]*"),
)
_FILTER_PATH = f"{__name__}.TokenRedactingFilter"


def redact_tokens(text: str) -> str:
    """``text`` with every token replaced by :data:`REDACTED` (see the module docstring).

    Parameters
    ----------
    text : str
        A log message or one of its arguments (a path with its query string).

    Returns
    -------
    str
        The same text, tokens redacted; unchanged when it holds none.
    """
    if not text:
        return text
    for pattern in _PATTERNS:
        text = pattern.sub(lambda match: match.group(1) + REDACTED, text)
    return text


def _redact(value: Any) -> Any:
    return redact_tokens(value) if isinstance(value, str) else value


class TokenRedactingFilter(logging.Filter):
    """Redact tokens from a record's message and arguments; never drops a record.

    The arguments are rewritten in place of the originals and keep their number and order,
    so uvicorn's access formatter (which unpacks the five of an access line) still works.
    """

    def filter(self, record: logging.LogRecord) -> bool:
        """Rewrite ``record`` (always kept: returns True)."""
        if isinstance(record.msg, str):
            record.msg = redact_tokens(record.msg)
        args = record.args
        if isinstance(args, tuple):
            record.args = tuple(_redact(a) for a in args)
        elif isinstance(args, Mapping):
            record.args = {k: _redact(v) for k, v in args.items()}
        return True


def install_token_redaction(loggers: tuple[str, ...] = REDACTED_LOGGERS) -> None:
    """Add a :class:`TokenRedactingFilter` to each of ``loggers`` (once; idempotent).

    A filter on a logger sees only the records logged on that logger, which is where
    uvicorn logs requests and handshakes.
    """
    for name in loggers:
        logger = logging.getLogger(name)
        if not any(isinstance(f, TokenRedactingFilter) for f in logger.filters):
            logger.addFilter(TokenRedactingFilter())


def uvicorn_log_config() -> dict[str, Any]:
    """uvicorn's default logging configuration with the token filter on its two loggers.

    Pass it as ``log_config`` to :func:`uvicorn.run`: uvicorn applies its logging
    configuration when it starts, so the filter is part of that configuration rather than
    added to loggers it then reconfigures.
    """
    from uvicorn.config import LOGGING_CONFIG

    config: dict[str, Any] = copy.deepcopy(LOGGING_CONFIG)
    config.setdefault("filters", {})["cardiopace_redact_tokens"] = {"()": _FILTER_PATH}
    loggers = config.setdefault("loggers", {})
    for name in REDACTED_LOGGERS:
        entry = loggers.setdefault(name, {})
        entry["filters"] = [*entry.get("filters", []), "cardiopace_redact_tokens"]
    return config
