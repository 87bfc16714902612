"""The HTTP and WebSocket API of the service (FastAPI).

:func:`cardiopace.api.app.create_app` builds the application; :mod:`cardiopace.api.deps`
holds the dependencies routes share, :mod:`cardiopace.api.auth` and :mod:`cardiopace.api.csrf`
the authentication and the origin checks. The routes call :mod:`cardiopace.services`, whose
domain errors :mod:`cardiopace.api.errors` turns into HTTP answers: status codes are chosen
only in this package.
"""

from __future__ import annotations

__all__: list[str] = []
