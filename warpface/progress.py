"""Progress bars and messages on stderr; silent with quiet=True."""
from __future__ import annotations

import sys

from tqdm import tqdm

__all__ = ["Reporter"]


class Reporter:
    """Stage progress bars (tqdm on stderr) and one-line messages."""

    def __init__(self, quiet: bool = False):
        self.quiet = quiet

    def bar(self, total: int, desc: str):
        """A progress bar of ``total`` steps on stderr (a silent one when quiet)."""
        return tqdm(total=total, desc=desc, file=sys.stderr, disable=self.quiet, leave=False, dynamic_ncols=True,
                    bar_format="{desc:<22} {percentage:3.0f}%|{bar:30}| {n_fmt}/{total_fmt} [{elapsed}]")

    def info(self, msg: str):
        """A message on stderr, unless quiet."""
        if not self.quiet:
            tqdm.write(msg, file=sys.stderr)

    def warn(self, msg: str):
        """A warning on stderr, always."""
        tqdm.write(f"warpface: warning: {msg}", file=sys.stderr)
