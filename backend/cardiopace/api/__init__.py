"""The HTTP and WebSocket API of the service (FastAPI).

:func:`cardiopace.api.app.create_app` builds the application; :mod:`cardiopace.api.deps`
holds the dependencies routes share; HTTP errors are raised only in this package.
"""

from __future__ import annotations

__all__: list[str] = []
