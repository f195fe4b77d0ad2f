"""OpenUSD I/O: the only package of warpface that imports ``pxr``."""
from .capture import describe_capture, read_capture
from .tracked import read_tracked, write_tracked
from .validate import check_file

__all__ = ["read_capture", "describe_capture", "write_tracked", "read_tracked", "check_file"]
