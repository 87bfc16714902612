"""Cross-site request forgery: where a cookie-authenticated request or a socket comes from.

A browser sends the :data:`~cardiopace.api.auth.COOKIE_NAME` cookie by itself, so a request
that changes something by cookie must come from this service's own pages or an allowed
origin (:func:`check_request_origin`); the cookie's SameSite=Strict is then not the only
guard. A bearer header is set by a script that holds the token, which no other site can do.
A WebSocket handshake from a browser must name an allowed origin (:func:`check_ws_origin`).
"""

from __future__ import annotations

from urllib.parse import urlsplit

from fastapi import Request, WebSocket

from cardiopace.settings import Settings

__all__ = ["SAFE_METHODS", "check_request_origin", "check_ws_origin"]

SAFE_METHODS = frozenset({"GET", "HEAD", "OPTIONS"})
"""The methods that change nothing, which need no origin check."""


def _own_origin(request: Request) -> str:
    # as the browser addressed us (the Host header), which the allowed origins may not
    # list when the server listens on 0.0.0.0 or behind a proxy
    return f"{request.url.scheme}://{request.url.netloc}".lower()


def _origin_of(url: str) -> str | None:
    try:
        parts = urlsplit(url.strip())
    except ValueError:
        return None
    if parts.scheme not in ("http", "https") or not parts.netloc:
        return None
    return f"{parts.scheme}://{parts.netloc}".lower()


def check_request_origin(request: Request, settings: Settings) -> str | None:
    """Why a cookie-authenticated, state-changing request is refused, or None if it is not.

    The request must name where it comes from, and that must be this service's own origin
    (scheme and ``Host`` of the request) or one of ``settings.allowed_origins``:

    - ``Origin``, which browsers send on every POST, PATCH and DELETE (``fetch`` sends the
      page's origin; chromium checked);
    - ``Origin: null``, which a browser sends for a form posted from a page whose referrer
      policy is ``no-referrer`` (ours are) even to its own origin, and for a sandboxed
      frame: accepted only if the browser's ``Sec-Fetch-Site`` says ``same-origin`` (a
      header no page can set);
    - without ``Origin``: ``Sec-Fetch-Site: same-origin``, else the ``Referer``'s origin.

    A request with none of these (a script's, not a browser's) must use the
    ``Authorization`` header instead.

    Parameters
    ----------
    request : Request
    settings : Settings
        Gives ``allowed_origins``.

    Returns
    -------
    str or None
        The 403's detail, naming the origin found and what is allowed.
    """
    allowed = {_own_origin(request), *(o.lower().rstrip("/") for o in settings.allowed_origins)}
    origin = request.headers.get("origin")
    fetch_site = request.headers.get("sec-fetch-site", "").strip().lower()
    if origin is not None and origin.strip().lower() != "null":
        found = origin.strip().rstrip("/").lower()
        if found in allowed:
            return None
        return (
            f"cross-origin request refused: Origin {origin.strip()[:100]!r} is not this "
            "service's origin nor an allowed origin; a script must send "
            "'Authorization: Bearer <token>' instead of the cookie"
        )
    if fetch_site == "same-origin":
        return None
    referer = request.headers.get("referer")
    if origin is None and referer is not None:
        if _origin_of(referer) in allowed:
            return None
        return (
            "cross-origin request refused: the Referer is not this service's origin nor "
            "an allowed origin"
        )
    return (
        "cross-origin request refused: a request authenticated by the cookie that changes "
        "something must carry an Origin (or Referer) header of this service's origin; a "
        "script must send 'Authorization: Bearer <token>' instead of the cookie"
    )


def check_ws_origin(websocket: WebSocket, settings: Settings) -> bool:
    """Whether a WebSocket handshake's ``Origin`` is allowed.

    A browser always sends ``Origin``; it must be one of ``settings.allowed_origins``
    (compared without case and trailing slash). A handshake without ``Origin`` comes from a
    non-browser client (a gateway, a script) and is allowed: it still has to present a token.
    """
    origin = websocket.headers.get("origin")
    if origin is None:
        return True
    wanted = origin.strip().rstrip("/").lower()
    return any(wanted == allowed.lower() for allowed in settings.allowed_origins)
