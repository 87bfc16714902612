"""The domain errors a service function raises, one class per kind of refusal.

Each carries the message the user reads. :mod:`cardiopace.api.errors` maps the classes to
status codes: :class:`Invalid` 422, :class:`Conflict` 409, :class:`NotFound` 404,
:class:`Unauthenticated` 401, :class:`Forbidden` 403, :class:`Throttled` 429,
:class:`Unavailable` 503.
"""

from __future__ import annotations

__all__ = [
    "Conflict",
    "DomainError",
    "Forbidden",
    "Invalid",
    "NotFound",
    "Throttled",
    "Unauthenticated",
    "Unavailable",
]


class DomainError(Exception):
    """A request the service refuses; ``str(exc)`` is the reason, fit for the user.

    Parameters
    ----------
    message : str
        The reason.
    retry_after : int, optional
        Seconds after which the same request may succeed.
    """

    def __init__(self, message: str, *, retry_after: int | None = None) -> None:
        super().__init__(message)
        self.message = message
        self.retry_after = retry_after


class Invalid(DomainError):
    """The request is well formed but not acceptable (a band outside the exercise's)."""


class Conflict(DomainError):
    """The object is in a state that does not allow the request (a live session)."""


class NotFound(DomainError):
    """No such object for this clinician: another clinician's looks missing."""

    @classmethod
    def of(cls, what: str) -> NotFound:
        """``"<what> not found"``."""
        return cls(f"{what} not found")


class Unauthenticated(DomainError):
    """No valid credentials."""


class Forbidden(DomainError):
    """Authenticated, or not, but refused (a cross-origin request by cookie)."""


class Throttled(DomainError):
    """Too many attempts; ``retry_after`` says when to try again."""


class Unavailable(DomainError):
    """The service cannot do it now (every worker busy, no renderer)."""
