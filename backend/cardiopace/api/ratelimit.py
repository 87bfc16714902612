"""Rate limiting of failed logins: :class:`LoginRateLimiter`, :func:`get_login_limiter`.

What is limited
---------------
Only *failed* logins count. Within any sliding window of :attr:`LoginRateLimiter.window_s`
seconds (default 300 s = 5 min), at most :attr:`~LoginRateLimiter.max_per_email` failures
(default 5) per normalised e-mail and :attr:`~LoginRateLimiter.max_per_address` failures
(default 20) per client address are allowed. Once a key is at its limit, further logins
with that e-mail or from that address are refused with a 429 and ``Retry-After`` (the
seconds until the oldest failure of the window leaves it) *before the password is looked
at*, so a password cannot be guessed faster than the limit however many requests are sent.
A refused attempt is not a failure: it neither extends nor refills the window. A
successful login does not count, and it clears that e-mail's failures (not the address's,
so logging in to one's own account does not reset the limit of an address that guesses
at others).

The algorithm is a sliding-window log: each key keeps the monotonic times of its failures
in the window (at most the limit's number, so a key costs O(limit) memory). It was chosen
over a token bucket because its answer is exact ("5 failures in any 5 minutes") and its
``Retry-After`` is exact too.

Memory stays bounded: a key whose newest failure has left the window is dropped (keys are
kept in order of their last failure, so expired ones are found at the front, amortised
O(1) per failure), and each table holds at most :attr:`~LoginRateLimiter.max_keys` keys
(default 10 000), the least recently failed dropped first. Dropping a live key under a
flood of distinct keys forgets its failures; the other table (an address spraying many
e-mails, or many addresses aiming at one e-mail) still limits the attack.

Per process
-----------
The limiter lives in the memory of one server process (``app.state.login_limiter``,
created on first use). Two server processes double the effective limit, ``n`` processes
multiply it by ``n``, and a restart forgets all failures. That is acceptable here: the
limit is there to make online guessing impractical, and 10 or 40 guesses per e-mail per
5 minutes instead of 5 changes nothing against a password of at least 10 characters
hashed with argon2id (the real defence); a deployment runs one or a few processes, not
hundreds. A shared limiter (Redis) would be needed only for a large fleet.

Known trade-off: anyone who knows a clinician's e-mail can keep that account refused for
5 minutes at a time by failing 5 logins (the per-e-mail limit is what stops a guesser who
rotates addresses). The refusal says when to retry, and the account is not disabled.

The client address is ``request.client.host``: the peer, or, behind a reverse proxy with
uvicorn's ``--proxy-headers``, the address the trusted proxy forwards. Without
``--proxy-headers`` behind a proxy every client shares the proxy's address, and the
per-address limit then throttles them all together.
"""

from __future__ import annotations

import math
import threading
import time
from collections import OrderedDict, deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Literal

from starlette.requests import Request

__all__ = [
    "DEFAULT_MAX_KEYS",
    "DEFAULT_MAX_PER_ADDRESS",
    "DEFAULT_MAX_PER_EMAIL",
    "DEFAULT_WINDOW_S",
    "LoginRateLimiter",
    "Refusal",
    "get_login_limiter",
]

DEFAULT_MAX_PER_EMAIL = 5
"""Failed logins allowed per normalised e-mail within the window."""
DEFAULT_MAX_PER_ADDRESS = 20
"""Failed logins allowed per client address within the window."""
DEFAULT_WINDOW_S = 300.0
"""Length of the sliding window, in seconds (5 minutes)."""
DEFAULT_MAX_KEYS = 10_000
"""Most keys each table (e-mails, addresses) holds before the oldest are dropped."""

LimitKind = Literal["email", "address"]

_STATE_ATTR = "login_limiter"
_create_lock = threading.Lock()


@dataclass(frozen=True)
class Refusal:
    """Why a login is refused before its password is checked.

    Attributes
    ----------
    limit : {"email", "address"}
        Which limit was reached (the one with the longer wait when both are).
    retry_after_s : int
        Whole seconds until a login can be tried again (at least 1): the value of the
        ``Retry-After`` header.
    first : bool
        True for the first refusal of the key since it reached its limit; later refusals
        of the same blocked period are False (the route audits only the first, so that a
        flood of refused requests cannot fill the audit log).
    """

    limit: LimitKind
    retry_after_s: int
    first: bool


@dataclass
class _Window:
    stamps: deque[float] = field(default_factory=deque)
    refused: bool = False


class _Table:
    """Failure times per key, oldest-failed key first; not thread-safe (the limiter locks)."""

    def __init__(self) -> None:
        self.windows: OrderedDict[str, _Window] = OrderedDict()

    def prune(self, now: float, window_s: float) -> None:
        horizon = now - window_s
        while self.windows:
            key, win = next(iter(self.windows.items()))
            if win.stamps and win.stamps[-1] > horizon:
                break
            del self.windows[key]

    def live(self, key: str, now: float, window_s: float) -> _Window | None:
        win = self.windows.get(key)
        if win is None:
            return None
        horizon = now - window_s
        while win.stamps and win.stamps[0] <= horizon:
            win.stamps.popleft()
            win.refused = False
        if not win.stamps:
            del self.windows[key]
            return None
        return win

    def add(self, key: str, now: float, limit: int, max_keys: int) -> None:
        win = self.windows.get(key)
        if win is None:
            win = self.windows[key] = _Window()
        else:
            self.windows.move_to_end(key)
        win.stamps.append(now)
        while len(win.stamps) > max(limit, 1):
            win.stamps.popleft()
        while len(self.windows) > max(max_keys, 1):
            self.windows.popitem(last=False)


class LoginRateLimiter:
    """Sliding-window limits on failed logins per e-mail and per client address.

    Thread-safe (the login route runs in the thread pool). The limits are plain attributes,
    read on every call, so a test may change them at any time.

    Parameters
    ----------
    max_per_email : int
        Failures allowed per e-mail within the window (default 5), at least 1.
    max_per_address : int
        Failures allowed per client address within the window (default 20), at least 1.
    window_s : float
        Window length in seconds (default 300).
    max_keys : int
        Most keys per table (default 10 000).
    clock : callable
        Monotonic seconds; default :func:`time.monotonic` (tests pass a fake one).

    Raises
    ------
    ValueError
        If a limit or ``max_keys`` is below 1, or ``window_s`` is not positive.

    Examples
    --------
    >>> now = [0.0]
    >>> limiter = LoginRateLimiter(max_per_email=2, clock=lambda: now[0])
    >>> limiter.record_failure("10.0.0.1", "a@example.org")
    >>> limiter.check("10.0.0.1", "a@example.org") is None
    True
    >>> limiter.record_failure("10.0.0.1", "a@example.org")
    >>> limiter.check("10.0.0.1", "a@example.org")
    Refusal(limit='email', retry_after_s=300, first=True)
    >>> now[0] = 300.0
    >>> limiter.check("10.0.0.1", "a@example.org") is None
    True
    """

    def __init__(
        self,
        *,
        max_per_email: int = DEFAULT_MAX_PER_EMAIL,
        max_per_address: int = DEFAULT_MAX_PER_ADDRESS,
        window_s: float = DEFAULT_WINDOW_S,
        max_keys: int = DEFAULT_MAX_KEYS,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        if min(max_per_email, max_per_address, max_keys) < 1 or not window_s > 0:
            raise ValueError("limits and max_keys must be >= 1 and window_s > 0")
        self.max_per_email = max_per_email
        self.max_per_address = max_per_address
        self.window_s = window_s
        self.max_keys = max_keys
        self.clock = clock
        self._lock = threading.Lock()
        self._emails = _Table()
        self._addresses = _Table()

    def check(self, address: str, email: str) -> Refusal | None:
        """None if a login with ``email`` from ``address`` may be tried now, else why not.

        Parameters
        ----------
        address : str
            The client address.
        email : str
            The normalised e-mail (:func:`cardiopace.api.accounts.normalise_email`).
        """
        with self._lock:
            now = self.clock()
            blocked: list[tuple[int, LimitKind, bool]] = []
            keys: tuple[tuple[LimitKind, _Table, int, str], ...] = (
                ("email", self._emails, self.max_per_email, email),
                ("address", self._addresses, self.max_per_address, address),
            )
            for kind, table, limit, key in keys:
                win = table.live(key, now, self.window_s)
                if win is None or len(win.stamps) < limit:
                    continue
                # the failure that must leave the window before one more attempt fits
                leaving = win.stamps[len(win.stamps) - max(limit, 1)]
                wait = max(1, math.ceil(leaving + self.window_s - now))
                blocked.append((wait, kind, not win.refused))
                win.refused = True
            if not blocked:
                return None
            wait, kind, _ = max(blocked)
            return Refusal(kind, wait, any(first for _, _, first in blocked))

    def record_failure(self, address: str, email: str) -> None:
        """Count a failed login (a wrong password, an unknown or disabled account)."""
        with self._lock:
            now = self.clock()
            for table, limit, key in (
                (self._emails, self.max_per_email, email),
                (self._addresses, self.max_per_address, address),
            ):
                table.prune(now, self.window_s)
                table.add(key, now, limit, self.max_keys)

    def record_success(self, address: str, email: str) -> None:
        """A successful login: forget the e-mail's failures (the address's stay)."""
        with self._lock:
            self._emails.windows.pop(email, None)

    def key_count(self) -> tuple[int, int]:
        """How many e-mails and addresses are tracked now (for tests and monitoring)."""
        with self._lock:
            return len(self._emails.windows), len(self._addresses.windows)


def get_login_limiter(request: Request) -> LoginRateLimiter:
    """The app's limiter, ``request.app.state.login_limiter``, created on first use.

    A test may set that attribute before the first login to inject its own limiter (a fake
    clock, other limits), or change the attributes of the one created here.
    """
    state = request.app.state
    limiter = getattr(state, _STATE_ATTR, None)
    if limiter is None:
        with _create_lock:
            limiter = getattr(state, _STATE_ATTR, None)
            if limiter is None:
                limiter = LoginRateLimiter()
                setattr(state, _STATE_ATTR, limiter)
    if not isinstance(limiter, LoginRateLimiter):
        raise TypeError(f"app.state.{_STATE_ATTR} must be a LoginRateLimiter, got {limiter!r}")
    return limiter
