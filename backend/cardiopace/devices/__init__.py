"""Device layer: sample records, pure byte-level parsers, and (later) transport adapters.

The parsers here (:mod:`.line_protocol`, :mod:`.csafe`, :mod:`.ble`) are pure: bytes in,
records out, no I/O, no clock, no asyncio. The transport classes call them.
"""

__all__: list[str] = []
