"""``python -m carrl``: the ``carrl`` command (see ``carrl.cli``)."""

from carrl.cli import main

raise SystemExit(main())
