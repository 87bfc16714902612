"""The service layer: what each API request does, as plain functions over the store.

A service function takes plain arguments (the clinician, ids, the parsed body) and a
SQLAlchemy session, does the work (checks, writes, the audit row, the commit) and returns
store rows or plain values. It knows nothing of HTTP: it raises a
:class:`~cardiopace.services.errors.DomainError`, which the API's one handler
(:func:`cardiopace.api.errors.install`) turns into the status code and body the API
documents. The routes in :mod:`cardiopace.api.routes` only parse, call one service function
and shape the response.

- :mod:`~cardiopace.services.errors`: the domain errors;
- :mod:`~cardiopace.services.audit`: the audit log's rows;
- :mod:`~cardiopace.services.access`: a clinician's own subjects, sessions and devices;
- :mod:`~cardiopace.services.auth`, :mod:`~cardiopace.services.subjects`,
  :mod:`~cardiopace.services.devices`, :mod:`~cardiopace.services.sessions`,
  :mod:`~cardiopace.services.session_setup`, :mod:`~cardiopace.services.personal`,
  :mod:`~cardiopace.services.reports`: one module per resource.
"""

from __future__ import annotations

__all__: list[str] = []
