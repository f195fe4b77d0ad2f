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
        return tqdm(total=total, desc=desc, file=sys.stderr, disable=self.quiet, leave=False, dynamic_ncols=True,
                    bar_format="{desc:<22} {percentage:3.0f}%|{bar:30}| {n_fmt}/{total_fmt} [{elapsed}]")

    def info(self, msg: str):
        if not self.quiet:
            tqdm.write(msg, file=sys.stderr)

    def warn(self, msg: str):
        tqdm.write(f"warpface: warning: {msg}", file=sys.stderr)
