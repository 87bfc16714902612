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

Several processes
-----------------
Without Redis the limiter lives in the memory of one server process
(``app.state.login_limiter``, created on first use), and a restart forgets all failures.
With ``CARDIOPACE_REDIS_URL`` (several processes behind a load balancer) it is
:class:`SharedLoginRateLimiter`: the same rule and the same answers, with each key's
failure times in a Redis sorted set, read and written by one Lua script per call (atomic,
so two processes cannot both let a sixth guess through), on the wall clock that the
processes share. The limits then hold for the whole service, not per process. Keys are
SHA-256 digests of the e-mail and the address (no personal data in Redis) and expire with
the window, so Redis memory is bounded by the failure rate times the window; the
``max_keys`` bound applies to the in-process table only. If Redis cannot be reached, a
call falls back to the process's own table (logged): the limit is then per process again,
never absent.

Known trade-off: anyone who knows a clinician's e-mail can keep that account refused for
5 minutes at a time by failing 5 logins (the per-e-mail limit is what stops a guesser who
rotates addresses). The refusal says when to retry, and the account is not disabled.

The client address is ``request.client.host``: the peer, or, behind a reverse proxy with
uvicorn's ``--proxy-headers``, the address the trusted proxy forwards. Without
``--proxy-headers`` behind a proxy every client shares the proxy's address, and the
per-address limit then throttles them all together.
"""

from __future__ import annotations

import hashlib
import logging
import math
import threading
import time
import uuid
from collections import OrderedDict, deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Literal

from starlette.requests import Request

__all__ = [
    "DEFAULT_MAX_KEYS",
    "DEFAULT_MAX_PER_ADDRESS",
    "DEFAULT_MAX_PER_EMAIL",
    "DEFAULT_WINDOW_S",
    "LoginRateLimiter",
    "Refusal",
    "SharedLoginRateLimiter",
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


_log = logging.getLogger(__name__)

# KEYS: e-mail log, address log, e-mail refused mark, address refused mark
# ARGV: now, window_s, e-mail limit, address limit
# returns, per limit reached: kind index (1 e-mail, 2 address), wait (s, string), first (0/1)
_CHECK = """
local now, window = tonumber(ARGV[1]), tonumber(ARGV[2])
local out = {}
for i = 1, 2 do
  local key, mark, limit = KEYS[i], KEYS[i + 2], tonumber(ARGV[i + 2])
  redis.call('ZREMRANGEBYSCORE', key, '-inf', now - window)
  local n = redis.call('ZCARD', key)
  if n >= limit then
    local leaving = tonumber(redis.call('ZRANGE', key, n - limit, n - limit, 'WITHSCORES')[2])
    local wait = math.max(1, math.ceil(leaving + window - now))
    local first = redis.call('SET', mark, '1', 'NX', 'PX', wait * 1000) and 1 or 0
    table.insert(out, i)
    table.insert(out, tostring(wait))
    table.insert(out, first)
  else
    redis.call('DEL', mark)
  end
end
return out
"""

# KEYS: e-mail log, address log; ARGV: now, window_s, e-mail limit, address limit, member
_FAIL = """
local now, window = tonumber(ARGV[1]), tonumber(ARGV[2])
for i = 1, 2 do
  local key, limit = KEYS[i], tonumber(ARGV[i + 2])
  redis.call('ZADD', key, now, ARGV[5])
  redis.call('ZREMRANGEBYSCORE', key, '-inf', now - window)
  redis.call('ZREMRANGEBYRANK', key, 0, -(limit + 1))
  redis.call('PEXPIRE', key, math.ceil(window * 1000))
end
return 1
"""


class SharedLoginRateLimiter(LoginRateLimiter):
    """The same limits across every server process, in Redis (see the module docstring).

    Parameters
    ----------
    redis_url : str
    prefix : str
        Key prefix (several services may share one Redis).
    clock : callable
        Wall-clock seconds shared by the processes; default :func:`time.time`.
    **limits
        As for :class:`LoginRateLimiter`.
    """

    def __init__(
        self,
        redis_url: str,
        *,
        prefix: str = "cardiopace:login:",
        clock: Callable[[], float] = time.time,
        **limits: Any,
    ) -> None:
        import redis

        super().__init__(clock=clock, **limits)
        self.prefix = prefix
        self._redis = redis.Redis.from_url(redis_url, socket_timeout=2.0)
        self._check = self._redis.register_script(_CHECK)
        self._fail = self._redis.register_script(_FAIL)

    def _keys(self, address: str, email: str) -> list[str]:
        def digest(kind: str, value: str) -> str:
            return hashlib.sha256(f"{kind}\0{value}".encode()).hexdigest()

        e, a = digest("email", email), digest("address", address)
        p = self.prefix
        return [
            f"{p}email:{e}",
            f"{p}address:{a}",
            f"{p}refused:email:{e}",
            f"{p}refused:address:{a}",
        ]

    def _args(self) -> list[float | int]:
        return [self.clock(), self.window_s, self.max_per_email, self.max_per_address]

    def check(self, address: str, email: str) -> Refusal | None:
        try:
            out = self._check(keys=self._keys(address, email), args=self._args())
        except Exception as exc:  # Redis away: the process's own limit, never none
            _log.warning("login limiter: Redis unreachable (%s): limiting per process", exc)
            return super().check(address, email)
        blocked: list[tuple[int, LimitKind, bool]] = []
        for i in range(0, len(out), 3):
            kind: LimitKind = "email" if int(out[i]) == 1 else "address"
            blocked.append((int(out[i + 1]), kind, bool(int(out[i + 2]))))
        if not blocked:
            return None
        wait, kind, _ = max(blocked)
        return Refusal(kind, wait, any(first for _, _, first in blocked))

    def record_failure(self, address: str, email: str) -> None:
        try:
            self._fail(keys=self._keys(address, email)[:2], args=[*self._args(), uuid.uuid4().hex])
        except Exception as exc:
            _log.warning("login limiter: Redis unreachable (%s): limiting per process", exc)
            super().record_failure(address, email)

    def record_success(self, address: str, email: str) -> None:
        keys = self._keys(address, email)
        try:
            self._redis.delete(keys[0], keys[2])
        except Exception as exc:
            _log.warning("login limiter: Redis unreachable (%s): limiting per process", exc)
        super().record_success(address, email)

    def key_count(self) -> tuple[int, int]:
        """How many e-mails and addresses Redis tracks now (a scan: for tests)."""
        emails = sum(1 for _ in self._redis.scan_iter(match=f"{self.prefix}email:*"))
        addresses = sum(1 for _ in self._redis.scan_iter(match=f"{self.prefix}address:*"))
        return emails, addresses

    def close(self) -> None:
        """Close the Redis connection pool."""
        self._redis.close()


def get_login_limiter(request: Request) -> LoginRateLimiter:
    """The app's limiter, ``request.app.state.login_limiter``, created on first use: a
    :class:`SharedLoginRateLimiter` when the settings name a Redis server, else a
    :class:`LoginRateLimiter`.

    A test may set that attribute before the first login to inject its own limiter (a fake
    clock, other limits), or change the attributes of the one created here.
    """
    state = request.app.state
    limiter = getattr(state, _STATE_ATTR, None)
    if limiter is None:
        with _create_lock:
            limiter = getattr(state, _STATE_ATTR, None)
            if limiter is None:
                settings = getattr(state, "settings", None)
                url = getattr(settings, "redis_url", "") if settings is not None else ""
                limiter = SharedLoginRateLimiter(url) if url else LoginRateLimiter()
                setattr(state, _STATE_ATTR, limiter)
    if not isinstance(limiter, LoginRateLimiter):
        raise TypeError(f"app.state.{_STATE_ATTR} must be a LoginRateLimiter, got {limiter!r}")
    return limiter
