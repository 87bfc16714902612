"""Device layer: sample records, pure byte-level parsers, and the transport adapters.

The parsers here (:mod:`.line_protocol`, :mod:`.csafe`, :mod:`.ble`) are pure: bytes in,
records out, no I/O, no clock, no asyncio. The transports (:mod:`.simulated`,
:mod:`.serial`, :mod:`.ble_client`, :mod:`.websocket`, built by :mod:`.factory`) call
them and implement :class:`.base.DeviceClient`.
"""

__all__: list[str] = []
