"""Probing the loading's states while the loading goes on.

The loading is one single-threaded FreeFEM process: on a machine with more cores the
others would wait for it. :class:`ProbeAhead` watches ``DIR/loading/states`` and runs the
probes of each state as soon as the loading has written it, on ``workers`` processes.
The probe stage that follows the loading finds their ``probe.h5`` stamped with the key
of its own inputs (state mesh and damage, wave program, arguments) and keeps them, so the
result is the same as probing after the loading; only the waiting is gone.

A state counts as written when its ``fields.txt`` exists (the loading renames it into
place last) and is newer than the start of this loading run: a state left by an earlier
run, which this one may rewrite, is not probed ahead, unless it is one a resumed loading
keeps (``kept``, from :func:`cemgran.loading.states_kept_on_resume`): those are probed
from the start, beside the resumed loading.
"""

from __future__ import annotations

import multiprocessing
import os
import signal
import threading
import time
from collections.abc import Callable, Iterable
from concurrent.futures import Executor, Future, ProcessPoolExecutor
from pathlib import Path

from .config import RunConfig
from .probing import probe_stage, state_probe_tasks

Task = tuple[str, float, str, str]     # state, frequency (MHz), direction, polarisation


def _worker_init(parent_pid: int, poll_s: float = 1.0) -> None:
    """In each probe worker: end with the process that made the pool.

    A worker whose ``cemgran run`` is killed (kill, kill -9, a scheduler's time limit)
    would otherwise go on with the probes already queued to it, each a FreeFEM process
    of minutes (seen: a killed paper run's worker started two more probes). A thread
    watches the parent's pid; when the worker is orphaned it sends itself SIGTERM, turned
    into SystemExit so that the running FreeFEM program is killed on the way out
    (:func:`cemgran.freefem.run`), then ends the process. PR_SET_PDEATHSIG is no use
    here: it fires when the *thread* that spawned the worker ends, and the pool spawns
    from the watcher thread.
    """
    def _exit(signum, frame):
        signal.signal(signal.SIGTERM, signal.SIG_IGN)   # a second one would cut the clean-up
        # the pool's worker loop takes the SystemExit for a task's result and would wait
        # for the next task: once the running one has cleaned up, end the process
        threading.Timer(2.0, os._exit, args=(128 + signum,)).start()
        raise SystemExit(128 + signum)

    signal.signal(signal.SIGTERM, _exit)

    def _watch_parent():
        while os.getppid() == parent_pid:
            time.sleep(poll_s)
        os.kill(os.getpid(), signal.SIGTERM)

    threading.Thread(target=_watch_parent, name="parent-watch", daemon=True).start()


def _probe_task(args) -> str:
    cfg, out, state, f, d, pol = args
    return str(probe_stage(cfg, out, state, f, d, polarisation=pol))


def _label(t: Task) -> str:
    """``e0.0040 at 0.15 MHz along y``, and `` (S)`` after it for a shear probe."""
    return f"{t[0]} at {t[1]:g} MHz along {t[2]}" + (" (S)" if t[3] == "S" else "")


def written_states(out: str | Path, since: float, kept: Iterable[str] = ()) -> list[str]:
    """States of ``DIR/loading/states`` complete and written at or after ``since`` (epoch s),
    or named in ``kept`` (those a resumed loading keeps, written before it started)."""
    root = Path(out) / "loading" / "states"
    if not root.is_dir():
        return []
    kept = set(kept)
    names = []
    for p in root.iterdir():
        done = p / "fields.txt"
        if done.is_file() and (p / "mesh.msh").is_file() and (
                p.name in kept or done.stat().st_mtime >= since):
            names.append(p.name)
    return sorted(names, key=lambda n: (n != "initial", n))


class ProbeAhead:
    """Run the probes of the loading's states as the loading writes them.

    Parameters
    ----------
    cfg : RunConfig
        The run's configuration (its ``probe`` section says which states and frequencies).
    out : path-like
        The run directory.
    workers : int
        Probes side by side (the cores the loading leaves free).
    log : callable, optional
        Receives one line per probe started, finished or failed.
    poll_s : float
        Seconds between two looks at the states directory.
    executor : Executor, optional
        Where the probes run (default: a pool of ``workers`` fresh processes).
    task : callable, optional
        What runs one probe, given ``(cfg, out, state, frequency, direction,
        polarisation)``.
    kept : iterable of str
        States written before this loading started that it keeps (a resumed loading's
        states up to its checkpoint): probed ahead as the new ones.
    """

    def __init__(self, cfg: RunConfig, out: str | Path, workers: int,
                 log: Callable[[str], None] | None = None, poll_s: float = 5.0,
                 executor: Executor | None = None, task: Callable | None = None,
                 kept: Iterable[str] = ()):
        if workers < 1:
            raise ValueError(f"workers must be >= 1, got {workers}")
        self.cfg, self.out, self.log, self.poll_s = cfg, Path(out), log or (lambda s: None), poll_s
        self.since = time.time() - 1.0        # mtime resolution: a state written now counts
        self.kept = tuple(kept)
        self.task = task or _probe_task
        # spawn: the watcher is a thread beside the loading's pipe, fork would copy both
        self.pool = executor or ProcessPoolExecutor(
            max_workers=workers, mp_context=multiprocessing.get_context("spawn"),
            initializer=_worker_init, initargs=(os.getpid(),))
        self.futures: dict[Task, Future] = {}
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._thread = threading.Thread(target=self._watch, name="probe-ahead", daemon=True)
        self._thread.start()

    def wanted(self, state: str) -> bool:
        """Whether the configuration probes ``state`` (all stored states when it lists none)."""
        listed = self.cfg.probe.states
        return not listed or state in listed

    def ready(self) -> list[Task]:
        """The probe tasks whose state is written and that are not submitted yet."""
        tasks = []
        for s in written_states(self.out, self.since, self.kept):
            if not self.wanted(s):
                continue
            tasks += [t for t in state_probe_tasks(self.cfg, s) if t not in self.futures]
        return tasks

    def submit_ready(self) -> int:
        """Submit every ready task; returns how many."""
        with self._lock:
            if self._stop.is_set():
                return 0
            new = self.ready()
            for t in new:
                fut = self.pool.submit(self.task, (self.cfg, str(self.out), *t))
                fut.add_done_callback(lambda fu, t=t: self._done(t, fu))
                self.futures[t] = fut
                self.log(f"probe ahead: {_label(t)} queued")
        return len(new)

    def _done(self, t: Task, fut: Future) -> None:
        if fut.cancelled():
            return
        exc = fut.exception()
        if exc is None:
            self.log(f"probe ahead: {_label(t)} done")
        else:   # the probe stage runs it again and reports the error where it belongs
            self.log(f"probe ahead: {_label(t)} failed: {exc}")

    def _watch(self) -> None:
        # a first look at once: a resumed loading's kept states are ready from the start
        while True:
            try:
                self.submit_ready()
            except Exception as exc:  # noqa: BLE001 - a look that fails is tried again
                self.log(f"probe ahead: {exc}")
            if self._stop.wait(self.poll_s):
                return

    def abort(self) -> None:
        """Stop at once (the run is interrupted): cancel what has not started and end the
        workers, whose SIGTERM kills the FreeFEM program each is running
        (:func:`_worker_init`). A ``kill`` of ``cemgran run`` otherwise waited in
        :meth:`finish` for the running probes, minutes each."""
        self._stop.set()
        with self._lock:
            for fut in self.futures.values():
                fut.cancel()
        # the pool's own processes (a private attribute of ProcessPoolExecutor, read before
        # shutdown clears it; another executor has none)
        procs = list((getattr(self.pool, "_processes", None) or {}).values())
        self.pool.shutdown(wait=False, cancel_futures=True)
        for proc in procs:
            if proc.is_alive():
                proc.terminate()

    def finish(self) -> dict[Task, str]:
        """Stop watching, cancel the probes not yet started and wait for the running ones.

        The probe stage that follows runs what is left with all the cores. Returns each
        submitted task's outcome: ``done``, ``cancelled`` or ``failed: <why>``.
        """
        self._stop.set()
        self._thread.join()
        with self._lock:
            for fut in self.futures.values():
                fut.cancel()
        self.pool.shutdown(wait=True)
        out = {}
        for t, fut in self.futures.items():
            if fut.cancelled():
                out[t] = "cancelled"
            else:
                out[t] = "done" if fut.exception() is None else f"failed: {fut.exception()}"
        return out
