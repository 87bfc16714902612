"""The whole service: the API of :mod:`cardiopace.api.app` with the session runtime.

:func:`create_service_app` adds to the base application the session routes, the
WebSockets, ``/api/health`` and the lifespan hooks that start the
:class:`~cardiopace.runtime.manager.SessionManager` once the database is migrated (marking
sessions a dead process left running as interrupted) and interrupt the live sessions at
shutdown, their data flushed.

With ``redis_url`` set, the bus is a :class:`~cardiopace.runtime.redis_bus.RedisBus` and the
manager a member of a :class:`~cardiopace.runtime.cluster.Cluster`: several processes then
share the sessions (leases, takeover, forwarded commands, every session live everywhere).
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Mapping
from typing import Any

from fastapi import FastAPI

from cardiopace.api.app import create_app
from cardiopace.api.pages import install_pages
from cardiopace.api.routes import config as config_routes
from cardiopace.api.routes import personal as personal_routes
from cardiopace.api.routes import protocols as protocol_routes
from cardiopace.api.routes import reports as report_routes
from cardiopace.api.routes import sessions as session_routes
from cardiopace.api.ws import router as ws_router
from cardiopace.devices.base import DeviceClient
from cardiopace.runtime.bus import Bus
from cardiopace.runtime.cluster import Cluster
from cardiopace.runtime.manager import SessionManager
from cardiopace.runtime.redis_bus import RedisBus
from cardiopace.science.controllers import Controller
from cardiopace.settings import Settings

__all__ = ["create_service_app"]

_log = logging.getLogger(__name__)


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
    app.include_router(config_routes.router)
    app.include_router(personal_routes.router)
    app.include_router(report_routes.router)
    app.include_router(ws_router)
    install_pages(app)

    @app.get("/api/health", tags=["health"])
    def health() -> dict[str, str]:
        """Liveness: 200 when the service answers (no authentication)."""
        return {"status": "ok"}

    async def start_runtime(app: FastAPI) -> None:
        settings = app.state.settings
        bus: Bus
        cluster: Cluster | None = None
        if settings.redis_url:
            cluster = Cluster(settings.redis_url, ttl_s=settings.lease_ttl_s)
            await cluster.start()
            bus = RedisBus(settings.redis_url, cluster.instance_id)
            await bus.start()
            app.state.redis_bus = bus
            _log.info("cluster member %s on %s", cluster.instance_id, settings.redis_url)
        else:
            bus = Bus()
        manager = SessionManager(
            app.state.sessionmaker,
            bus,
            device_factory=device_factory,
            controller_factory=controller_factory,
            cluster=cluster,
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
        redis_bus = getattr(app.state, "redis_bus", None)
        if redis_bus is not None:
            await redis_bus.close()
        pool = getattr(app.state, "report_pool", None)
        if pool is not None:
            pool.close()

    app.state.startup_hooks.append(start_runtime)
    app.state.shutdown_hooks.append(stop_runtime)
    return app
