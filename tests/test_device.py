"""Device selection and start (warpface.device)."""
import subprocess
import sys


def test_the_device_starts_on_a_thread_and_resolve_device_waits_for_it():
    """start_device starts Warp once, in the background; resolve_device then finds it started (a second
    start_device is a no-op), and a CPU run is unaffected.
    """
    code = ("import threading, warp as wp, warpface.device as d\n"
            "d.start_device(); t = d._starting; d.start_device()\n"
            "assert d._starting is t and t.name == 'warpface-device-start'\n"
            "print(d.resolve_device('cpu'), wp._src.context.runtime is not None, t.is_alive())\n")
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert p.returncode == 0, p.stderr
    assert p.stdout.split() == ["cpu", "True", "False"], p.stdout
