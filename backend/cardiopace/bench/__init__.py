"""The benchmarks, one module each, and their tooling.

- :mod:`~cardiopace.bench.core`: ER-estimator accuracy and throughput, H∞ design time
  (``cardiopace bench-core``), with the timing helpers of :mod:`~cardiopace.bench.core_timing`;
- :mod:`~cardiopace.bench.closed_loop`: every thesis case x controller x variant, the
  oracle and the cohort (``cardiopace bench``); :mod:`~cardiopace.bench.html` renders it
  as a page (``--html``);
- :mod:`~cardiopace.bench.vo2`: SBF against model-based VO2 control (``cardiopace bench-vo2``);
- :mod:`~cardiopace.bench.personal`: the personal-model start (``cardiopace bench-personal``);
- :mod:`~cardiopace.bench.load` (with :mod:`~cardiopace.bench.service`, the server
  processes it runs) and :mod:`~cardiopace.bench.flood`: the live service under load
  (``cardiopace bench-load``); :mod:`~cardiopace.bench.servers` starts the throwaway
  PostgreSQL and Redis of ``--setup cluster``;
- :mod:`~cardiopace.bench.simulate`: one VO2 protocol on a virtual subject
  (``cardiopace simulate --protocol``).

The virtual subjects, sensors and closed-loop runner they drive are in
:mod:`cardiopace.sim`.
"""
