"""What a stage of the run costs: wall time, CPU time and peak memory.

The memory of a run is that of its process tree: the Python driver, the FreeFEM programs
it starts and the probe workers beside the loading (each with its own FreeFEM). A
:class:`ResourceMeter` samples the resident set of every process of the tree from
``/proc`` on a thread, and keeps the largest sum (what the machine must hold at once;
pages shared between processes, such as libraries, count once per process, so it is
an upper bound) and the largest single process. A peak shorter than the sampling
interval can be missed; :func:`kernel_peak_process_mib` gives the kernel's own peak of
the processes waited for over the whole run.
"""

from __future__ import annotations

import os
import resource
import threading
import time
from collections import defaultdict
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path

PROC = Path("/proc")
PAGE_KIB = os.sysconf("SC_PAGE_SIZE") // 1024
CLOCK_TICKS = os.sysconf("SC_CLK_TCK")


def _parent_map(proc: Path = PROC) -> dict[int, list[int]]:
    """Parent pid → its children's pids, from every ``/proc/<pid>/stat``."""
    children: dict[int, list[int]] = defaultdict(list)
    for entry in proc.iterdir():
        if not entry.name.isdigit():
            continue
        try:
            stat = (entry / "stat").read_text()
        except OSError:          # the process ended while we looked
            continue
        # the command name (field 2) may hold spaces and parentheses: split after it
        ppid = int(stat.rsplit(")", 1)[1].split()[1])
        children[ppid].append(int(entry.name))
    return children


def process_rss_kib(pid: int, proc: Path = PROC) -> int:
    """Resident memory of process ``pid``, KiB; 0 once it has ended."""
    try:
        return int((proc / str(pid) / "statm").read_text().split()[1]) * PAGE_KIB
    except (OSError, IndexError, ValueError):
        return 0


def tree_rss_kib(root: int, proc: Path = PROC) -> tuple[int, int]:
    """Resident memory of process ``root`` and all its descendants.

    Parameters
    ----------
    root : int
        The pid at the top of the tree.
    proc : Path
        The proc file system (a test may point it elsewhere).

    Returns
    -------
    total, largest : int
        The sum over the tree, and the largest single process, KiB.
    """
    children = _parent_map(proc)
    total = largest = 0
    todo = [root]
    while todo:
        pid = todo.pop()
        todo.extend(children.get(pid, ()))
        resident = process_rss_kib(pid, proc)
        total += resident
        largest = max(largest, resident)
    return total, largest


def descendants_cpu_s(root: int, proc: Path = PROC) -> float:
    """CPU time of the processes still running below ``root`` (not ``root`` itself), with
    that of the children they have waited for; ``getrusage`` sees a child only once it
    has been waited for, so a loading's FreeFEM is invisible to it until it ends.

    Parameters
    ----------
    root : int
        The pid at the top of the tree.
    proc : Path
        The proc file system.

    Returns
    -------
    float
        Seconds (utime + stime + cutime + cstime of each descendant).
    """
    children = _parent_map(proc)
    ticks = 0
    todo = list(children.get(root, ()))
    while todo:
        pid = todo.pop()
        todo.extend(children.get(pid, ()))
        try:
            fields = (proc / str(pid) / "stat").read_text().rsplit(")", 1)[1].split()
            # fields 14-17 of stat (utime, stime, cutime, cstime); 3 is fields[0] here
            ticks += sum(int(f) for f in fields[11:15])
        except (OSError, IndexError, ValueError):
            continue
    return ticks / CLOCK_TICKS


@dataclass
class StageResources:
    """What one stage used.

    Attributes
    ----------
    wall_s, cpu_s : float
        Wall-clock time, and CPU time of the driver and of every process it waited for.
    peak_tree_mib : float
        The largest sampled sum of the resident memory of the run's processes, MiB.
    peak_process_mib : float
        The largest sampled single process, MiB.
    samples : int
        How many times the tree was sampled.
    """

    wall_s: float = 0.0
    cpu_s: float = 0.0
    peak_tree_mib: float = 0.0
    peak_process_mib: float = 0.0
    samples: int = 0

    def as_dict(self) -> dict:
        return {k: round(v, 2) if isinstance(v, float) else v for k, v in asdict(self).items()}

    @classmethod
    def combined(cls, parts: list[StageResources]) -> StageResources:
        """Several attempts of one stage as one: times and samples summed, peaks the
        largest."""
        return cls(wall_s=sum(p.wall_s for p in parts), cpu_s=sum(p.cpu_s for p in parts),
                   peak_tree_mib=max(p.peak_tree_mib for p in parts),
                   peak_process_mib=max(p.peak_process_mib for p in parts),
                   samples=sum(p.samples for p in parts))


def _cpu_seconds() -> float:
    own = resource.getrusage(resource.RUSAGE_SELF)
    kids = resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + kids.ru_utime + kids.ru_stime


class ResourceMeter:
    """Measure a block of work: ``with ResourceMeter() as m: ...; m.result``.

    Parameters
    ----------
    interval_s : float
        Seconds between two samples of the process tree.
    pid : int, optional
        The top of the tree (default: this process).
    on_progress : callable, optional
        Called with :meth:`so_far` about every ``progress_s`` seconds while the block
        runs, from the sampling thread (a record that outlives a kill -9).
    progress_s : float
        Seconds between two calls of ``on_progress``.
    """

    def __init__(self, interval_s: float = 1.0, pid: int | None = None,
                 on_progress: Callable[[StageResources], None] | None = None,
                 progress_s: float = 30.0):
        if interval_s <= 0:
            raise ValueError(f"interval_s = {interval_s} is invalid; allowed: > 0")
        if progress_s <= 0:
            raise ValueError(f"progress_s = {progress_s} is invalid; allowed: > 0")
        self.interval_s = interval_s
        self.pid = os.getpid() if pid is None else pid
        self.result = StageResources()
        self.on_progress = on_progress
        self.progress_s = progress_s
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def so_far(self) -> StageResources:
        """What the block has used until now: its wall time, the CPU time of this
        process, of the children it has waited for and of those still running, and the
        peaks sampled so far."""
        r = self.result
        cpu = _cpu_seconds() - self._cpu0
        if self.pid == os.getpid():
            cpu += descendants_cpu_s(self.pid)
        return StageResources(wall_s=time.monotonic() - self._t0, cpu_s=cpu,
                              peak_tree_mib=r.peak_tree_mib,
                              peak_process_mib=r.peak_process_mib, samples=r.samples)

    def _sample(self) -> None:
        try:
            total, largest = tree_rss_kib(self.pid)
        except OSError:          # /proc unreadable: no sample rather than no run
            return
        r = self.result
        r.peak_tree_mib = max(r.peak_tree_mib, total / 1024)
        r.peak_process_mib = max(r.peak_process_mib, largest / 1024)
        r.samples += 1

    def _run(self) -> None:
        last = time.monotonic()
        while not self._stop.wait(self.interval_s):
            self._sample()
            if self.on_progress is not None and time.monotonic() - last >= self.progress_s:
                last = time.monotonic()
                try:
                    self.on_progress(self.so_far())
                except Exception:  # noqa: BLE001 - a record lost, not the memory samples
                    pass

    def __enter__(self) -> ResourceMeter:
        self._t0, self._cpu0 = time.monotonic(), _cpu_seconds()
        self._sample()
        self._thread = threading.Thread(target=self._run, name="resource-meter", daemon=True)
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join()
        self._sample()
        r = self.result
        r.wall_s = time.monotonic() - self._t0
        r.cpu_s = _cpu_seconds() - self._cpu0


def kernel_peak_process_mib() -> float:
    """The kernel's peak resident memory of this process and of the largest process it
    has waited for, over their lifetimes (``ru_maxrss``, KiB on Linux), MiB. It sees
    the peak a sample misses, but only of processes that have ended."""
    return max(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss,
               resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss) / 1024


def format_mib(mib: float) -> str:
    """``2345.0`` → ``"2.29 GiB"``, ``512.3`` → ``"512 MiB"``."""
    return f"{mib / 1024:.2f} GiB" if mib >= 1024 else f"{mib:.0f} MiB"
