"""The one exception users see: a one-line message naming the file or prim, what was expected and what was found."""

__all__ = ["WarpfaceError"]


class WarpfaceError(Exception):
    """Bad input or an unusable environment. The CLI prints ``warpface: error: <message>`` and exits 1."""
