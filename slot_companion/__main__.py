"""``python -m slot_companion`` = the ``slot-companion`` command."""

from .cli import main

raise SystemExit(main())
