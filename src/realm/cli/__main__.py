"""``python -m realm.cli``: the ``realm`` command without an installed entry point."""

from realm.cli import main

raise SystemExit(main())
