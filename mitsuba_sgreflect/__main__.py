"""``python -m mitsuba_sgreflect``: the ``sgreflect`` command line (see cli.py)."""
from .cli import main

raise SystemExit(main())
