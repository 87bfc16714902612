"""The runtime's domain error."""

from __future__ import annotations

__all__ = ["SessionError"]


class SessionError(RuntimeError):
    """A session cannot do what was asked in its state; the message says why.

    Attributes
    ----------
    code : str
        ``"not_found"``, ``"conflict"`` or ``"invalid"``.
    """

    def __init__(self, code: str, message: str) -> None:
        super().__init__(message)
        self.code = code
