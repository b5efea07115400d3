"""A run directory: one writer at a time, and one configuration.

A run directory holds the files of one configuration (its ``config.toml``) and is written
by one process at a time:

- :class:`RunLock` is an advisory ``flock`` on ``DIR/.cemgran.lock``; the file also holds
  the holder's PID and command line, so a second writer can say who holds it. The kernel
  releases a ``flock`` when its process dies, so a lock file left by a ``kill -9`` is
  recognised as stale (the file is there, the lock is free) and taken over.
- :func:`claim` compares a command's configuration with the directory's ``config.toml``:
  a different one is refused, naming the keys that differ, unless ``force`` moves the
  old results aside (they are never deleted).

Read-only commands (``cemgran dvv`` on a run's files, ``cemgran render``) take no lock.
"""

from __future__ import annotations

import fcntl
import json
import logging
import os
import sys
import time
import tomllib
from pathlib import Path

from .config import RESOURCE_LIMIT_KEYS, RunConfig, from_dict, leaves, merge_tables, to_dict

LOGGER = logging.getLogger("cemgran")

LOCK_NAME = ".cemgran.lock"
CONFIG_NAME = "config.toml"


class RunDirError(RuntimeError):
    """A run directory cannot be used as asked: locked, another run's, or not a run."""


# Locks this process holds: path -> [open file, depth], so that a command that holds the
# lock can call library functions that take it again (flock locks conflict between two
# open file descriptions, even within one process).
_HELD: dict[str, list] = {}


def _describe(info: dict) -> str:
    started = info.get("started")
    when = time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(started)) if started else "?"
    return f"PID {info.get('pid', '?')} ({info.get('command', '?')}, since {when})"


def _read_holder(path: Path) -> dict:
    try:
        return json.loads(path.read_text() or "{}")
    except (OSError, ValueError):
        return {}


class RunLock:
    """Exclusive writer's lock on a run directory (a context manager, re-entrant).

    Parameters
    ----------
    run_dir : path-like
        The run directory (created if missing).
    log : callable, optional
        Receives the message said when a stale lock is taken over (default: the
        ``cemgran`` logger's warning, on stderr when no reporter runs).

    Raises
    ------
    RunDirError
        On entry, at once, when another live process holds the lock: the message names
        its PID and command line.
    """

    def __init__(self, run_dir: str | Path, log=None):
        self.run_dir = Path(run_dir)
        self.path = self.run_dir / LOCK_NAME
        self.log = log or LOGGER.warning

    def __enter__(self) -> RunLock:
        key = str(self.path.resolve()) if self.path.parent.exists() else str(self.path)
        if key in _HELD:
            _HELD[key][1] += 1
            self._key = key
            return self
        self.run_dir.mkdir(parents=True, exist_ok=True)
        key = str(self.path.resolve())
        f = open(self.path, "a+")
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = _read_holder(self.path)
            f.close()
            raise RunDirError(
                f"{self.run_dir} is being written by {_describe(holder)}; wait for it to "
                "finish, or use another --out") from None
        previous = _read_holder(self.path)
        if previous.get("pid") and previous.get("pid") != os.getpid():
            self.log(f"{self.run_dir}: taking over the stale lock of {_describe(previous)}, "
                     "which ended without releasing it")
        f.seek(0)
        f.truncate()
        f.write(json.dumps({"pid": os.getpid(), "command": " ".join(sys.argv),
                            "started": round(time.time(), 1)}) + "\n")
        f.flush()
        _HELD[key] = [f, 1]
        self._key = key
        return self

    def __exit__(self, *exc) -> None:
        entry = _HELD[self._key]
        entry[1] -= 1
        if entry[1] == 0:
            f = entry[0]
            f.seek(0)
            f.truncate()        # an empty file: released, not stale
            f.flush()
            fcntl.flock(f, fcntl.LOCK_UN)
            f.close()
            del _HELD[self._key]


def read_run_config(run_dir: str | Path) -> RunConfig | None:
    """The configuration a run directory holds, or None where it has no ``config.toml``."""
    path = Path(run_dir) / CONFIG_NAME
    if not path.is_file():
        return None
    try:
        data = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise RunDirError(f"{path} is not valid TOML ({exc}); move the directory aside "
                          "or fix the file") from None
    base = to_dict(RunConfig())
    merge_tables(base, data)
    return from_dict(RunConfig, base)


def config_differences(old: RunConfig, new: RunConfig) -> list[tuple[str, object, object]]:
    """The dotted keys whose values differ, with the old and the new value."""
    a, b = dict(leaves(old)), dict(leaves(new))
    return [(k, a.get(k), b.get(k)) for k in sorted(set(a) | set(b)) if a.get(k) != b.get(k)]


def require_run(run_dir: str | Path) -> RunConfig:
    """The configuration of an existing run; a clear error, and nothing created, if none."""
    run_dir = Path(run_dir)
    cfg = read_run_config(run_dir)
    if cfg is None:
        what = "no config.toml" if run_dir.is_dir() else "no such directory"
        raise RunDirError(f"{run_dir} is not a cemgran run: {what} (make one with "
                          "`cemgran run --preset small --out DIR`)")
    return cfg


def move_aside(run_dir: str | Path) -> Path:
    """Move every file of ``run_dir`` but its lock into a new sibling directory.

    Returns the directory they went to, ``DIR.superseded-YYYYmmdd-HHMMSS[-N]``.
    """
    run_dir = Path(run_dir)
    stamp = time.strftime("%Y%m%d-%H%M%S")
    dest = run_dir.with_name(f"{run_dir.name}.superseded-{stamp}")
    n = 1
    while dest.exists():
        n += 1
        dest = run_dir.with_name(f"{run_dir.name}.superseded-{stamp}-{n}")
    dest.mkdir()
    for entry in sorted(run_dir.iterdir()):
        if entry.name != LOCK_NAME:
            entry.rename(dest / entry.name)
    return dest


def claim(run_dir: str | Path, cfg: RunConfig, force: bool = False, log=None) -> None:
    """Make ``run_dir`` the directory of ``cfg``, or refuse; call it holding the lock.

    A directory without ``config.toml`` is taken as is (a new run). One whose configuration
    equals ``cfg`` but for :data:`cemgran.config.RESOURCE_LIMIT_KEYS` is kept (its stages are
    cached or resumed; ``config.toml`` takes the new limits). One with another configuration
    is refused with the keys that differ, unless ``force``: its files are then moved aside
    (:func:`move_aside`), not deleted.

    Raises
    ------
    RunDirError
        The directory belongs to another configuration and ``force`` is false.
    """
    log = log or LOGGER.warning
    old = read_run_config(run_dir)
    if old is None:
        return
    # a new time or memory limit changes no result: the run keeps its directory and its cache
    diff = [d for d in config_differences(old, cfg) if d[0] not in RESOURCE_LIMIT_KEYS]
    if not diff:
        return
    if not force:
        shown = "\n".join(f"  {k}: {a!r} in the directory, {b!r} asked" for k, a, b in diff[:20])
        more = f"\n  ... and {len(diff) - 20} more" if len(diff) > 20 else ""
        raise RunDirError(
            f"{run_dir} holds a run of another configuration ({len(diff)} "
            f"key{'s' if len(diff) > 1 else ''} differ):\n{shown}{more}\n"
            "Use a new --out for this configuration, or --force to move the old results "
            "aside (nothing is deleted) and start this one here.")
    dest = move_aside(run_dir)
    log(f"{run_dir}: the results of the previous configuration were moved to {dest}")

