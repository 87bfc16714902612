"""The session runtime: clocks, protocol phases, the 10-s control tick, the bus.

One asyncio task per live session (:class:`~cardiopace.runtime.session.SessionRunner`),
owned by the :class:`~cardiopace.runtime.manager.SessionManager`. The runtime calls the pure
science core (estimators, controllers, safety rules) and does the I/O around it: device
samples in, the store and the bus out.
"""
