"""``python -m warpface``: the command line."""
from .cli import run

run()
