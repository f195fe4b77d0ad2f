"""``python -m warpface``: the command line."""
from .cli import main

raise SystemExit(main())
