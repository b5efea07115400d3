"""A process that holds a run directory's writer's lock, for the tests of run safety."""

import subprocess
import sys
from pathlib import Path

HOLDER = """
import sys, time
from cemgran.rundir import RunLock
with RunLock(sys.argv[1]):
    print("locked", flush=True)
    time.sleep(float(sys.argv[2]))
"""


def start_holder(run: Path, seconds: float = 60.0) -> subprocess.Popen:
    """Start it on ``run`` and return once it holds the lock (its command line ends with
    ``holder-of-the-lock``); the caller kills it."""
    proc = subprocess.Popen([sys.executable, "-c", HOLDER, str(run), str(seconds),
                             "holder-of-the-lock"], stdout=subprocess.PIPE, text=True)
    assert proc.stdout.readline().strip() == "locked"
    return proc
