"""``python -m cardiopace.cli``: the ``cardiopace`` command."""

from cardiopace.cli import main

raise SystemExit(main())
