"""Process helpers of the tests: the FreeFEM programs a stage or an ensemble started."""

import os
from pathlib import Path


def freefem_pids_under(root: Path) -> list[int]:
    """PIDs of the FreeFem++ processes whose working directory is ``root`` or below it."""
    root = Path(root).resolve()
    found = []
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            if "FreeFem" not in (d / "comm").read_text() and \
                    b"FreeFem++" not in (d / "cmdline").read_bytes():
                continue
            cwd = Path(os.readlink(d / "cwd"))
        except OSError:                 # gone, or not ours to read
            continue
        if cwd == root or root in cwd.parents:
            found.append(int(d.name))
    return found


def cmdline(pid: int) -> bytes:
    """The command line of process ``pid`` (NUL-separated), empty once it is gone."""
    try:
        return (Path("/proc") / str(pid) / "cmdline").read_bytes()
    except OSError:
        return b""
