"""One live session: device samples in, the 10-s control tick, the store and the bus out.

One module per concern:

============== ==============================================================================
module         what it holds
============== ==============================================================================
``config``     :class:`RunnerConfig`, :class:`SubjectInfo`, the timing constants,
               :func:`wait_done`
``intake``     device time to session time, and a batch sorted into store rows (pure)
``alarms``     alarms raised and cleared on the bus and in the store; device faults; the
               safety rules' events
``outbox``     the control-log outbox: each row stored before its cue is sent, delivery marks
``slot``       the HR controller slot: first design, updates, redesigns, the last good
               controller
``modes``      who sets ER_T, by :class:`~cardiopace.runtime.protocols.ProtocolMode`
``vo2``        the live VO2 estimate
``tick``       the tick's decisions, pure: :func:`~.tick.decide_tick`, the row, the cue's
               release
``writes``     the session's store writes, behind its fence
``runner``     :class:`SessionRunner`, the asyncio tasks around them, doing the I/O
============== ==============================================================================
"""

from cardiopace.runtime.session.config import RunnerConfig, SubjectInfo, wait_done
from cardiopace.runtime.session.runner import SessionRunner

__all__ = ["RunnerConfig", "SessionRunner", "SubjectInfo", "wait_done"]
