"""OpenUSD I/O: the only package of warpface that imports ``pxr``."""
from .capture import capture_times, describe_capture, read_capture
from .tracked import read_tracked, write_tracked
from .transferred import read_target, write_transferred
from .validate import check_file

__all__ = ["read_capture", "capture_times", "describe_capture", "write_tracked", "read_tracked", "read_target", "write_transferred",
           "check_file"]
