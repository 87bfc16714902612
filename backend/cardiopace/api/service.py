"""The whole service: the API of :mod:`cardiopace.api.app` with the session runtime.

:func:`create_service_app` adds to the base application the session routes, the
WebSockets, ``/api/health`` and the lifespan hooks that start the
:class:`~cardiopace.runtime.manager.SessionManager` once the database is migrated (marking
sessions a dead process left running as interrupted) and interrupt the live sessions at
shutdown, their data flushed.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any

from fastapi import FastAPI

from cardiopace.api.app import create_app
from cardiopace.api.pages import install_pages
from cardiopace.api.routes import personal as personal_routes
from cardiopace.api.routes import protocols as protocol_routes
from cardiopace.api.routes import reports as report_routes
from cardiopace.api.routes import sessions as session_routes
from cardiopace.api.ws import router as ws_router
from cardiopace.devices.base import DeviceClient
from cardiopace.runtime.bus import Bus
from cardiopace.runtime.manager import SessionManager
from cardiopace.science.controllers import Controller
from cardiopace.settings import Settings

__all__ = ["create_service_app"]


def create_service_app(
    settings: Settings | None = None,
    *,
    device_factory: Callable[[Mapping[str, Any]], DeviceClient] | None = None,
    controller_factory: Callable[[str], Controller] | None = None,
    on_started: Callable[[FastAPI], Any] | None = None,
) -> FastAPI:
    """The cardiopace service.

    Parameters
    ----------
    settings : Settings, optional
    device_factory, controller_factory : callable, optional
        Passed to the :class:`SessionManager` (tests inject faulty parts).
    on_started : callable, optional
        ``on_started(app)``, awaited after the runtime started (``serve --demo`` uses it).
    """
    app = create_app(settings)
    app.include_router(session_routes.router)
    app.include_router(protocol_routes.router)
    app.include_router(personal_routes.router)
    app.include_router(report_routes.router)
    app.include_router(ws_router)
    install_pages(app)

    @app.get("/api/health", tags=["health"])
    def health() -> dict[str, str]:
        """Liveness: 200 when the service answers (no authentication)."""
        return {"status": "ok"}

    async def start_runtime(app: FastAPI) -> None:
        manager = SessionManager(
            app.state.sessionmaker,
            Bus(),
            device_factory=device_factory,
            controller_factory=controller_factory,
        )
        app.state.manager = manager
        await manager.startup()
        if on_started is not None:
            result = on_started(app)
            if hasattr(result, "__await__"):
                await result

    async def stop_runtime(app: FastAPI) -> None:
        manager = getattr(app.state, "manager", None)
        if manager is not None:
            await manager.shutdown()

    app.state.startup_hooks.append(start_runtime)
    app.state.shutdown_hooks.append(stop_runtime)
    return app
