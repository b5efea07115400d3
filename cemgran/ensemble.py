"""Ensembles: many runs of one configuration, over packings (seeds) and parameter sweeps.

An ensemble directory ``DIR`` holds:

- ``ensemble.toml``, its definition: the base configuration every member starts from
  (preset, ``--config`` file and ``--set`` overrides), the seeds and the sweep. A second
  ensemble of another definition on the same directory is refused, as a run directory of
  another configuration is (:func:`cemgran.rundir.claim`).
- ``members/<name>/``, one ordinary run directory per member (a seed crossed with one value
  of every swept key), made by :func:`cemgran.pipeline.run_pipeline`: its stage cache and
  its resume work as for ``cemgran run``.
- ``members.json``, what became of each member (finished, failed at which stage and why,
  after how many attempts).
- the report (:func:`ensemble_report`): ``ensemble.md``, ``ensemble.json``, ``ensemble.csv``
  and ``figures/``.

Members are scheduled by Dask distributed (:func:`run_ensemble`), each as one task: by
default on a ``LocalCluster`` of single-threaded worker processes, one per core, or on any
running scheduler. Dask is imported only when an ensemble runs.
"""

from __future__ import annotations

import contextlib
import csv
import itertools
import json
import logging
import math
import os
import re
import socket
import sys
import threading
import time
import tomllib
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from .config import (
    RUN_NAME_RE,
    ConfigError,
    RunConfig,
    _toml_value,
    dumps_toml,
    from_dict,
    load_config,
    merge_tables,
    parse_override,
    to_dict,
    validate,
    with_value,
)
from .cycles import loading_rows
from .pipeline import read_json
from .rundir import RunDirError, RunLock, config_differences
from .store import atomic_write_text

DEFINITION_NAME = "ensemble.toml"
MEMBERS_DIR = "members"
STATUS_NAME = "members.json"
SEED_KEY = "packing.seed"
# Attempts of a member before it is reported as failed: a failure of the machine (a worker
# lost, a full disk cleared meanwhile) gets a second chance; a failure of the configuration
# fails twice, the second time from the loading's checkpoint, so it costs little.
MAX_ATTEMPTS = 2
# Most members in one ensemble: each is a directory and a task; beyond this the
# definition is more likely a typo in --seeds (1-100000) than a plan.
MAX_MEMBERS = 100_000
# Points of the common strain grid of the loading curves' bands: finer than any preset's
# plotted resolution (the paper's loading has 110 steps), coarse enough for the CSV.
CURVE_POINTS = 300
# Strains of two members' states closer than this (strain, dimensionless) are one state:
# the nominal state strains of a preset, written with float round-off.
STRAIN_TOLERANCE = 1e-9


# ----------------------------------------------------------------------------- definition


def parse_seeds(text: str) -> tuple[int, ...]:
    """``"1-20"``, ``"1,3,5"`` or both mixed (``"1-4,10,12-13"``): the seeds, in order.

    Raises
    ------
    ConfigError
        Naming ``--seeds``, for anything else, a range that runs backwards, a seed given
        twice or a seed out of ``packing.seed``'s range.
    """
    seeds: list[int] = []
    for part in str(text).split(","):
        m = re.fullmatch(r"\s*(\d+)\s*(?:-\s*(\d+)\s*)?", part)
        if not m:
            raise ConfigError("--seeds", text, "integers and ranges, e.g. 1-20 or 1,3,5 or "
                              "1-4,10")
        lo = int(m.group(1))
        hi = int(m.group(2)) if m.group(2) is not None else lo
        if hi < lo:
            raise ConfigError("--seeds", text, f"ranges from low to high ({part.strip()} "
                              "runs backwards)")
        if hi - lo + 1 > MAX_MEMBERS:
            raise ConfigError("--seeds", text, f"at most {MAX_MEMBERS} seeds")
        seeds.extend(range(lo, hi + 1))
    twice = sorted(s for s, n in Counter(seeds).items() if n > 1)
    if twice:
        shown = ", ".join(map(str, twice[:10])) + (", ..." if len(twice) > 10 else "")
        raise ConfigError("--seeds", text, f"each seed once (given twice: {shown})")
    return tuple(seeds)


def _split_top_level(raw: str) -> list[str]:
    """Split at the commas outside brackets and quotes: ``[0.15, 1.5],[3.0]`` is two."""
    parts, depth, quote, cur = [], 0, None, []
    for ch in raw:
        if quote:
            quote = None if ch == quote else quote
        elif ch in "\"'":
            quote = ch
        elif ch == "[":
            depth += 1
        elif ch == "]":
            depth -= 1
        elif ch == "," and depth == 0:
            parts.append("".join(cur))
            cur = []
            continue
        cur.append(ch)
    parts.append("".join(cur))
    return [p.strip() for p in parts]


def parse_sweep(items: Sequence[str]) -> dict[str, tuple]:
    """``["bonds.yield_MPa=120,135,150", ...]`` → ``{"bonds.yield_MPa": (120, 135, 150)}``.

    Every value is read as the configuration's TOML values are
    (:func:`cemgran.config.parse_override`); an array value is written in brackets
    (``probe.frequencies_MHz=[0.75],[1.5]``). The values are checked against the
    configuration when the members are built (:meth:`Ensemble.members`).

    Raises
    ------
    ConfigError
        Naming ``--sweep``: no ``=``, no value, an empty value, a value or a key given
        twice, or ``packing.seed`` (which ``--seeds`` sets).
    """
    sweep: dict[str, tuple] = {}
    for text in items:
        key, sep, raw = text.partition("=")
        key = key.strip()
        if not sep or not key or not raw.strip():
            raise ConfigError("--sweep", text, "key=v1,v2,..., e.g. bonds.yield_MPa=120,135")
        if key == SEED_KEY:
            raise ConfigError("--sweep", text, f"a key other than {SEED_KEY} (use --seeds)")
        if key in sweep:
            raise ConfigError("--sweep", text, f"each key once ({key} is swept twice)")
        values = []
        for part in _split_top_level(raw):
            if not part:
                raise ConfigError("--sweep", text, "values separated by single commas")
            values.append(parse_override(f"{key}={part}")[1])
        if len({json.dumps(v) for v in values}) != len(values):
            raise ConfigError("--sweep", text, "each value once")
        sweep[key] = tuple(values)
    return sweep


def _value_text(value: Any) -> str:
    """A swept value in a member's name: short, exact, in ``[A-Za-z0-9._+-]``."""
    if isinstance(value, bool):
        text = "true" if value else "false"
    elif isinstance(value, float):
        text = f"{value:g}" if float(f"{value:g}") == value else repr(value)
    elif isinstance(value, (list, tuple)):
        text = "+".join(_value_text(v) for v in value)
    else:
        text = str(value)
    return re.sub(r"[^A-Za-z0-9._+-]", "_", text).replace("+", "_")


def _readable(value: Any) -> str:
    """A swept value as a reader writes it: ``120``, ``0.0015``, ``[0.75, 1.5]``."""
    if isinstance(value, float):
        return f"{value:g}" if float(f"{value:g}") == value else repr(value)
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_readable(v) for v in value) + "]"
    return _toml_value(value) if isinstance(value, bool) else str(value)


@dataclass(frozen=True)
class Member:
    """One run of an ensemble.

    Attributes
    ----------
    name : str
        Its directory's name under ``DIR/members/`` (``[A-Za-z0-9._-]``): the seed, then
        ``_<key>-<value>`` for each swept key (the key's last part unless two keys share it).
    seed : int
        Its ``packing.seed``.
    sweep : tuple of (str, value)
        The swept keys and the value this member takes of each, in the sweep's order.
    config : RunConfig
        Its validated configuration.
    """

    name: str
    seed: int
    sweep: tuple[tuple[str, Any], ...]
    config: RunConfig

    @property
    def case(self) -> str:
        """The member's sweep values as a label (``yield_MPa=120``); ``all`` without a
        sweep: the members of one case differ by their seed only."""
        return ", ".join(f"{k}={_readable(v)}" for k, v in self.sweep) or "all"


@dataclass(frozen=True)
class Ensemble:
    """The definition of an ensemble (``DIR/ensemble.toml``).

    Attributes
    ----------
    base : RunConfig
        The configuration every member starts from (its ``packing.seed`` is replaced).
    seeds : tuple of int
    sweep : dict
        Dotted key → the values swept; the members are the seeds crossed with every
        combination of values.
    """

    base: RunConfig
    seeds: tuple[int, ...]
    sweep: dict[str, tuple] = field(default_factory=dict)

    def labels(self) -> dict[str, str]:
        """Swept key → the label it has in member names (its last part, or the whole
        dotted key where two swept keys end alike)."""
        last = [k.rsplit(".", 1)[-1] for k in self.sweep]
        return {k: (k.rsplit(".", 1)[-1] if last.count(k.rsplit(".", 1)[-1]) == 1 else k)
                for k in self.sweep}

    def members(self) -> list[Member]:
        """Every member with its validated configuration, seeds outermost.

        Raises
        ------
        ConfigError
            The first member whose configuration is invalid: the key, the value and the
            allowed range, as for ``--set`` (a swept value out of range is found here,
            before anything runs).
        """
        n = len(self.seeds) * math.prod(len(v) for v in self.sweep.values())
        if n > MAX_MEMBERS:
            raise ConfigError("--seeds/--sweep", n, f"at most {MAX_MEMBERS} members")
        labels = self.labels()
        out: list[Member] = []
        keys = list(self.sweep)
        for seed in self.seeds:
            for combo in itertools.product(*(self.sweep[k] for k in keys)):
                cfg = with_value(self.base, SEED_KEY, seed)
                for k, v in zip(keys, combo):
                    cfg = with_value(cfg, k, v)
                name = f"seed{seed}" + "".join(f"_{labels[k]}-{_value_text(v)}"
                                               for k, v in zip(keys, combo))
                if RUN_NAME_RE.fullmatch(name):
                    cfg = replace(cfg, name=name)
                out.append(Member(name, seed, tuple(zip(keys, combo)), validate(cfg)))
        names = [m.name for m in out]
        if len(set(names)) != len(names):
            twice = sorted({x for x in names if names.count(x) > 1})
            raise ConfigError("--sweep", ", ".join(twice), "values that differ in a member's "
                              "name (two values are written alike there)")
        return out

    def to_toml(self) -> str:
        """``ensemble.toml``: the seeds, the sweep, then the base configuration in full."""
        sweep = "".join(f"{_toml_value(k)} = {_toml_value(list(v))}\n"
                        for k, v in self.sweep.items())
        return ("# The definition of a cemgran ensemble: every member is the [base] "
                "configuration\n# with packing.seed set to one of the seeds and one value "
                "of every swept key.\n"
                f"seeds = {_toml_value(list(self.seeds))}\n\n[sweep]\n{sweep}\n[base]\n"
                + dumps_toml(to_dict(self.base), "base."))

    @classmethod
    def from_toml(cls, text: str) -> Ensemble:
        """The definition written by :meth:`to_toml`."""
        data = tomllib.loads(text)
        base = to_dict(RunConfig())
        merge_tables(base, data.get("base", {}))
        return cls(validate(from_dict(RunConfig, base)), tuple(int(s) for s in data["seeds"]),
                   {k: tuple(v) for k, v in data.get("sweep", {}).items()})

    def differences(self, other: Ensemble) -> list[str]:
        """What differs from ``other``, one line each (empty: the same ensemble)."""
        diff = [f"{k}: {a!r} in the directory, {b!r} asked"
                for k, a, b in config_differences(self.base, other.base)]
        if self.seeds != other.seeds:
            diff.append(f"seeds: {list(self.seeds)} in the directory, {list(other.seeds)} asked")
        if _plain_sweep(self.sweep) != _plain_sweep(other.sweep):
            diff.append(f"sweep: {_plain_sweep(self.sweep)} in the directory, "
                        f"{_plain_sweep(other.sweep)} asked")
        return diff


def _plain_sweep(sweep: dict) -> dict:
    return json.loads(json.dumps({k: list(v) for k, v in sweep.items()}))


def define(preset: str | None = None, config_file: str | Path | None = None,
           overrides: Sequence[str] = (), seeds: str | Sequence[int] = "1",
           sweep: Sequence[str] | dict = (), base: RunConfig | None = None) -> Ensemble:
    """An ensemble's definition from the command's arguments; every member validated.

    Parameters
    ----------
    preset, config_file, overrides
        The base configuration, as for ``cemgran run`` (``--preset``, ``--config``,
        ``--set``); ``packing.seed`` is set by ``seeds`` and cannot be overridden.
    seeds : str or sequence of int
        ``"1-20"``, ``"1,3,5"`` (:func:`parse_seeds`) or the seeds themselves.
    sweep : sequence of str or dict
        ``["key=v1,v2", ...]`` (:func:`parse_sweep`) or ``{key: values}``.
    base : RunConfig, optional
        Start from this configuration instead of ``preset`` and ``config_file`` (an
        existing ensemble's base), then apply ``overrides``.

    Raises
    ------
    ConfigError
        Naming the argument or the key, the value and what is allowed.
    """
    if any(parse_override(o)[0] == SEED_KEY for o in overrides):
        raise ConfigError("--set", SEED_KEY, "not set here: --seeds gives every member's seed")
    if base is None:
        base = load_config(preset, config_file, list(overrides))
    else:
        for text in overrides:
            base = with_value(base, *parse_override(text))
        base = validate(base)
    seeds = parse_seeds(seeds) if isinstance(seeds, str) else tuple(int(s) for s in seeds)
    if not seeds:
        raise ConfigError("--seeds", seeds, "at least one seed")
    sweep = parse_sweep(sweep) if not isinstance(sweep, dict) else \
        {k: tuple(v) for k, v in sweep.items()}
    ens = Ensemble(base, seeds, sweep)
    ens.members()
    return ens


def read_definition(root: str | Path) -> Ensemble | None:
    """The definition in ``root/ensemble.toml``, or None where there is none."""
    path = Path(root) / DEFINITION_NAME
    if not path.is_file():
        return None
    try:
        return Ensemble.from_toml(path.read_text())
    except (tomllib.TOMLDecodeError, KeyError, TypeError, ValueError) as exc:
        raise RunDirError(f"{path} is not an ensemble definition ({exc}); move the "
                          "directory aside or fix the file") from None


def require_ensemble(root: str | Path) -> Ensemble:
    """The definition of an existing ensemble; a clear error, and nothing created, if none."""
    ens = read_definition(root)
    if ens is None:
        what = "no ensemble.toml" if Path(root).is_dir() else "no such directory"
        raise RunDirError(f"{root} is not a cemgran ensemble: {what} (make one with "
                          "`cemgran ensemble --preset small --seeds 1-3 --out DIR`)")
    return ens


def claim_ensemble(root: Path, ens: Ensemble) -> None:
    """Make ``root`` the directory of ``ens``, or refuse one of another definition; call it
    holding ``root``'s lock. A run directory (a ``config.toml``) is refused too."""
    if (root / "config.toml").is_file():
        raise RunDirError(f"{root} is a cemgran run, not an ensemble: use another --out")
    old = read_definition(root)
    if old is None:
        atomic_write_text(root / DEFINITION_NAME, ens.to_toml())
        return
    diff = old.differences(ens)
    if diff:
        shown = "\n".join(f"  {d}" for d in diff[:20])
        more = f"\n  ... and {len(diff) - 20} more" if len(diff) > 20 else ""
        raise RunDirError(
            f"{root} holds an ensemble of another definition ({len(diff)} "
            f"difference{'s' if len(diff) > 1 else ''}):\n{shown}{more}\n"
            "Use a new --out for this ensemble, or run the one there with "
            f"`cemgran ensemble --out {root} --resume`.")


# ----------------------------------------------------------------------------- members


class MemberFailed(RuntimeError):
    """A member's run failed: its name, the stage and the reason (picklable: it travels
    from the worker to the client)."""

    def __init__(self, member: str, stage: str, reason: str):
        super().__init__(member, stage, reason)
        self.member, self.stage, self.reason = member, stage, reason

    def __str__(self) -> str:
        return f"member {self.member} failed at stage {self.stage}: {self.reason}"


def member_dir(root: str | Path, name: str) -> Path:
    """The run directory of member ``name``."""
    return Path(root) / MEMBERS_DIR / name


def unfinished_stage(cfg: RunConfig, out: Path) -> str | None:
    """The first stage of the run in ``out`` that is not up to date, or None when every one
    is: recorded in ``stages.json`` with ``cfg``'s current key and outputs unchanged (what
    :func:`cemgran.pipeline.run_pipeline` would skip)."""
    from .pipeline import STAGES, outputs_changed, read_stage_records, stage_keys

    done = read_stage_records(out)
    keys = stage_keys(cfg)
    for stage in STAGES:
        if stage.name == "pack" and cfg.packing.kind == "block":
            continue
        record = done.get(stage.name)
        if record is None or record.get("key") != keys[stage.name] \
                or outputs_changed(stage, out, record) is not None:
            return stage.name
    return None


def member_finished(root: str | Path, member: Member) -> bool:
    """Whether a member is finished: its ``report/summary.json`` exists, its directory holds
    its configuration and every stage is cached (:func:`unfinished_stage`)."""
    from .rundir import read_run_config

    out = member_dir(root, member.name)
    if not (out / "report" / "summary.json").is_file():
        return False
    try:
        cfg = read_run_config(out)
    except RunDirError:
        return False
    return cfg is not None and not config_differences(cfg, member.config) \
        and unfinished_stage(member.config, out) is None


def _first_line(text: str, limit: int = 300) -> str:
    line = next((ln.strip() for ln in str(text).splitlines() if ln.strip()), "")
    return line if len(line) <= limit else line[:limit - 3] + "..."


class _ThreadStdout:
    """``sys.stdout`` while members run: each thread's prints go to its member's log (the
    workers of a threaded cluster share one ``sys.stdout``), other threads' to the stream
    it replaced."""

    def __init__(self, default):
        self.default = default
        self.local = threading.local()

    def _target(self):
        return getattr(self.local, "stream", None) or self.default

    def write(self, text: str) -> int:
        return self._target().write(text)

    def flush(self) -> None:
        self._target().flush()

    def __getattr__(self, name: str):
        return getattr(self.default, name)


_STDOUT_LOCK = threading.Lock()
_STDOUT_USERS = [0]


@contextlib.contextmanager
def _stdout_to(stream):
    """Send this thread's ``print`` output to ``stream`` meanwhile."""
    with _STDOUT_LOCK:
        if _STDOUT_USERS[0] == 0:
            sys.stdout = _ThreadStdout(sys.stdout)
        _STDOUT_USERS[0] += 1
        proxy = sys.stdout
    proxy.local.stream = stream
    try:
        yield
    finally:
        proxy.local.stream = None
        with _STDOUT_LOCK:
            _STDOUT_USERS[0] -= 1
            if _STDOUT_USERS[0] == 0:
                sys.stdout = proxy.default


def _undo_dask_malloc_setting() -> None:
    """Let FreeFEM have cemgran's allocator settings in a Dask worker.

    Dask's nanny starts its workers with ``MALLOC_TRIM_THRESHOLD_=65536`` (its
    ``distributed.nanny.pre-spawn-environ``); FreeFEM would inherit it instead of
    :data:`cemgran.freefem.MALLOC_ENV`, with which a factorisation of the paper's matrices
    takes 4.4-4.8 CPU-s instead of 5.1-5.2. The worker's own allocator read it at its
    start; only the programs it starts see the change.
    """
    try:
        import dask
    except ImportError:
        return
    theirs = dask.config.get("distributed.nanny.pre-spawn-environ", {}) or {}
    value = theirs.get("MALLOC_TRIM_THRESHOLD_")
    if value is not None and os.environ.get("MALLOC_TRIM_THRESHOLD_") == str(value):
        del os.environ["MALLOC_TRIM_THRESHOLD_"]


def run_member(member: Member, root: str, resume: bool = False) -> dict:
    """Run one member through the pipeline, in its directory: what a Dask task does.

    Its progress goes to its own ``run.log`` (nothing on the worker's terminal); one
    FreeFEM process at a time (a worker is one core).

    Returns
    -------
    dict
        ``{"name", "stages": {stage: "ran"/"cached"/"skipped"}, "wall_s", "host", "pid"}``.

    Raises
    ------
    MemberFailed
        With the stage that failed and the first line of its reason.
    """
    from .pipeline import StageError, run_pipeline
    from .progress import Reporter
    from .rundir import claim

    out = member_dir(root, member.name)
    t0 = time.monotonic()
    _undo_dask_malloc_setting()

    def log(message: str) -> None:          # a stale lock taken over: said in the log
        with open(out / "run.log", "a") as f:
            f.write(f"[{time.strftime('%H:%M:%S')}] {message}\n")

    try:
        with RunLock(out, log=log):
            claim(out, member.config)
            # what the stages print goes to the member's log, not the worker's terminal
            with Reporter(out / "run.log", stream=None, verbosity=0) as rep, \
                    open(out / "run.log", "a", buffering=1) as log, _stdout_to(log):
                status = run_pipeline(member.config, out, jobs=1, resume=resume,
                                      reporter=rep)
    except StageError as exc:
        # "stage 'load' failed: <the cause>\n<where the run directory is, how to resume>"
        m = re.match(r"stage '(\w+)' failed: ", str(exc))
        stage = m.group(1) if m else (unfinished_stage(member.config, out) or "?")
        if exc.__cause__ is not None:
            reason = str(exc.__cause__)
        else:
            reason = str(exc)[m.end():] if m else str(exc)
        raise MemberFailed(member.name, stage, _first_line(reason)) from None
    except RunDirError as exc:
        raise MemberFailed(member.name, "start", _first_line(str(exc))) from None
    except Exception as exc:  # noqa: BLE001 - any failure of a member is reported, not raised
        stage = unfinished_stage(member.config, out) or "?"
        raise MemberFailed(member.name, stage,
                           f"{type(exc).__name__}: {_first_line(str(exc))}") from None
    return {"name": member.name, "stages": status, "wall_s": round(time.monotonic() - t0, 1),
            "host": socket.gethostname(), "pid": os.getpid()}


def _failure(member: Member, exc: BaseException, root: Path) -> tuple[str, str]:
    """The stage and reason of a failed task: a member's own failure, or its worker's
    (lost, killed: the stage is the first one not finished)."""
    if isinstance(exc, MemberFailed):
        return exc.stage, exc.reason
    stage = unfinished_stage(member.config, member_dir(root, member.name)) or "?"
    return stage, f"{type(exc).__name__}: {_first_line(str(exc))}"


def read_status(root: str | Path) -> dict[str, dict]:
    """``DIR/members.json``: member → ``{status, attempts, stage, reason, wall_s, ...}``."""
    path = Path(root) / STATUS_NAME
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return {}


@dataclass
class Outcome:
    """What an ensemble run did.

    Attributes
    ----------
    finished : list of str
        Members finished by this run.
    stopped : list of str
        Members whose loading was stopped from outside (its memory limit, a kill -9):
        probed and reported as far as they reached; a resumed ensemble continues their
        loading from its checkpoint.
    skipped : list of str
        Members found finished (not run again).
    failed : dict
        Member → ``(stage, reason)`` of those that failed every attempt.
    report : Path or None
        ``ensemble.md``.
    """

    finished: list[str] = field(default_factory=list)
    stopped: list[str] = field(default_factory=list)
    skipped: list[str] = field(default_factory=list)
    failed: dict[str, tuple[str, str]] = field(default_factory=dict)
    report: Path | None = None


class _Progress:
    """One line per member as it ends, and a bar (a terminal) or a line (a pipe) for the
    ensemble."""

    def __init__(self, total: int, done: int, say: Callable[[str], None] | None,
                 stream=None):
        self.total, self.done, self.failed = total, done, 0
        self.t0 = time.monotonic()
        self.ran = 0
        stream = stream or sys.stdout
        self._say = say
        self.bar = None
        if say is None and getattr(stream, "isatty", lambda: False)():
            try:
                import tqdm
            except ImportError:
                tqdm = None
            if tqdm is not None:
                self.bar = tqdm.tqdm(total=total, initial=done, desc="ensemble", unit="member",
                                     file=stream, dynamic_ncols=True)
        self.stream = stream

    def line(self, text: str) -> None:
        text = f"[{time.strftime('%H:%M:%S')}] {text}"
        if self._say is not None:
            self._say(text)
        elif self.bar is not None:
            self.bar.write(text, file=self.stream)
        else:
            print(text, file=self.stream, flush=True)

    def member_ended(self, text: str, failed: bool = False) -> None:
        from .progress import format_duration

        self.done += 1
        self.ran += 1
        self.failed += failed
        self.line(f"[{self.done}/{self.total}] {text}")
        if self.bar is not None:
            self.bar.update(1)
            return
        elapsed = time.monotonic() - self.t0
        left = self.total - self.done
        eta = elapsed / self.ran * left if self.ran else float("nan")
        self.line(f"ensemble: {self.done - self.failed} of {self.total} finished, "
                  f"{self.failed} failed, {left} to go; elapsed {format_duration(elapsed)}"
                  + (f", left about {format_duration(eta)}" if left else ""))

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def _client(scheduler: str | None, workers: int | None, processes: bool):
    """A Dask client: of the running scheduler at ``scheduler``, or of a new LocalCluster of
    ``workers`` single-threaded workers (default: one per core)."""
    try:
        import dask
        from dask.distributed import Client, LocalCluster
    except ImportError as exc:
        raise RuntimeError(f"an ensemble runs on Dask distributed, which is not installed "
                           f"({exc}): pip install 'dask[distributed]'") from None

    if scheduler:
        return Client(scheduler), None
    n = workers or os.cpu_count() or 1
    # The workers' own logs are silenced: a member's failure is said by the progress lines.
    # A worker lost while running a member is that member's failure (retried once, as any
    # other): without this the scheduler would run it on up to three more workers. A worker
    # holds only the member it runs (saturation 1): the others wait at the scheduler, and
    # a worker lost loses no member queued behind its own.
    with dask.config.set({"distributed.scheduler.allowed-failures": 0,
                          "distributed.scheduler.worker-saturation": 1.0}):
        # memory_limit 0: a member's memory is its FreeFEM processes', which the
        # configuration's estimate checks (config.estimated_sizes); the worker's own
        # monitor would see the Python process only. The scheduler's web server on a free
        # port: two ensembles (or another Dask) on one machine do not clash.
        cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=processes,
                               memory_limit=0, dashboard_address=":0",
                               silence_logs=logging.CRITICAL)
    return Client(cluster), cluster


def run_ensemble(ens: Ensemble, root: str | Path, scheduler: str | None = None,
                 workers: int | None = None, resume: bool = False,
                 say: Callable[[str], None] | None = None, report: bool = True,
                 processes: bool = True) -> Outcome:
    """Run every member of ``ens`` that is not finished, on Dask, then the report.

    Parameters
    ----------
    ens : Ensemble
    root : path-like
        The ensemble directory (created; ``ensemble.toml`` records ``ens``).
    scheduler : str, optional
        Address of a running Dask scheduler (``tcp://host:8786``); default: a
        ``LocalCluster`` made for this run and closed at its end.
    workers : int, optional
        Workers of the local cluster (default: one per core); each runs one member at a
        time, with one FreeFEM process.
    resume : bool
        Let a member's interrupted loading go on from its last checkpoint (members are
        run with the pipeline's ``resume``); finished members are skipped either way.
    say : callable, optional
        Where the progress lines go (default: stdout, with a bar on a terminal).
    report : bool
        Make the ensemble's report at the end (:func:`ensemble_report`).
    processes : bool
        Workers are processes (default); False: threads of this process, for a quick look
        or a test of the scheduling.

    Returns
    -------
    Outcome

    Raises
    ------
    RunDirError
        ``root`` is being written by another process, or holds another definition.
    """
    root = Path(root)
    outcome = Outcome()
    members = ens.members()
    with RunLock(root, log=say):
        claim_ensemble(root, ens)
        status = read_status(root)
        progress = _Progress(len(members), 0, say)
        if ens.base.packing.kind == "block":
            progress.line("the block preset has no packing: its members differ by their "
                          "swept values only, not by their seed")
        try:
            _schedule(members, root, scheduler, workers, resume, processes, status, outcome,
                      progress)
        finally:
            progress.close()
            atomic_write_text(root / STATUS_NAME, json.dumps(status, indent=2) + "\n")
        if report:
            outcome.report = ensemble_report(root, say=progress.line)
    return outcome


def _count(n: int, noun: str) -> str:
    return f"{n} {noun}{'' if n == 1 else 's'}"


def _schedule(members: list[Member], root: Path, scheduler: str | None, workers: int | None,
              resume: bool, processes: bool, status: dict, outcome: Outcome,
              progress: _Progress) -> None:
    """Check the members that have a report, run the others, on one Dask cluster."""
    from dask.distributed import as_completed

    from .progress import format_duration

    client, cluster = _client(scheduler, workers, processes)
    try:
        # Whether a member with a report is finished takes the sha256 of its outputs
        # (loading.h5, the probes: about 0.5 GB for a paper run): done by the workers, side
        # by side, next to the files.
        reported = [m for m in members
                    if (member_dir(root, m.name) / "report" / "summary.json").is_file()]
        checks = client.map(member_finished, [str(root)] * len(reported), reported,
                            pure=False, key=[f"check-{m.name}" for m in reported])
        done = {m.name for m, ok in zip(reported, client.gather(checks)) if ok}
        for m in members:
            if m.name in done:
                outcome.skipped.append(m.name)
                status.setdefault(m.name, {}).update(status="finished")
        todo = [m for m in members if m.name not in done]
        progress.done = len(done)
        if progress.bar is not None:
            progress.bar.update(len(done))
        if done:
            progress.line(f"{len(done)} of {len(members)} members are finished already and "
                          "are not run again")
        if not todo:
            return
        n = len(client.scheduler_info()["workers"])
        where = scheduler or f"a local cluster of {_count(n, 'worker')}"
        progress.line(f"{_count(len(todo), 'member')} to run on {where}")
        futures, submitted = {}, []
        for m in todo:
            # resume: a member's own interrupted loading goes on from its checkpoint
            fut = client.submit(run_member, m, str(root), resume, pure=False,
                                key=f"member-{m.name}-1")
            futures[fut.key] = (m, 1)
            submitted.append(fut)
            status[m.name] = {"status": "queued", "attempts": 0}
        queue = as_completed(submitted)
        for fut in queue:
            m, attempt = futures.pop(fut.key)
            entry = status[m.name]
            entry["attempts"] = entry.get("attempts", 0) + 1
            if fut.status == "finished":
                r = fut.result()
                ran = [k for k, v in r["stages"].items() if v == "ran"]
                stage = next((k for k, v in r["stages"].items() if v == "stopped"), None)
                took = f"{format_duration(r['wall_s'])} on {r['host']}"
                # a stopped member's report stands for what was reached; a resume finishes it
                entry.update(status="stopped" if stage else "finished", wall_s=r["wall_s"],
                             host=r["host"], stage=stage,
                             reason="stopped from outside" if stage else None,
                             finished=round(time.time(), 1))
                (outcome.stopped if stage else outcome.finished).append(m.name)
                if stage:
                    said = (f"its {stage} stage was stopped from outside, after {took}; "
                            "reported as far as it reached, and a resumed ensemble "
                            "(--resume) continues it")
                else:
                    said = (f"finished in {took} "
                            f"({'ran ' + ', '.join(ran) if ran else 'every stage cached'})")
                progress.member_ended(f"{m.name}: {said}")
            else:
                stage, reason = _failure(m, fut.exception(), root)
                entry.update(status="failed", stage=stage, reason=reason,
                             finished=round(time.time(), 1))
                if attempt < MAX_ATTEMPTS:
                    again_from = ", the loading from its checkpoint" if stage == "load" \
                        else ""
                    progress.line(f"{m.name}: failed at stage {stage} ({reason}); "
                                  f"attempt {attempt + 1} of {MAX_ATTEMPTS}{again_from}")
                    again = client.submit(run_member, m, str(root), True, pure=False,
                                          key=f"member-{m.name}-{attempt + 1}")
                    futures[again.key] = (m, attempt + 1)
                    queue.add(again)
                else:
                    outcome.failed[m.name] = (stage, reason)
                    progress.member_ended(f"{m.name}: FAILED at stage {stage} after "
                                          f"{attempt} attempts: {reason} (log: "
                                          f"{member_dir(root, m.name) / 'run.log'})",
                                          failed=True)
            atomic_write_text(root / STATUS_NAME, json.dumps(status, indent=2) + "\n")
    finally:
        client.close()
        if cluster is not None:
            cluster.close()



# ----------------------------------------------------------------------------- report


def interval95(values: Sequence[float]) -> dict[str, float | int | None]:
    """Mean, standard deviation (ddof 1) and the 95 % confidence interval of the mean
    (Student's t with n - 1 degrees of freedom) of a sample; None where undefined (no
    value; the spread of a single one)."""
    v = np.asarray([x for x in values if x is not None and np.isfinite(x)], dtype=float)
    n = len(v)
    if n == 0:
        return {"n": 0, "mean": None, "std": None, "ci_lo": None, "ci_hi": None}
    mean = float(v.mean())
    if n == 1:
        return {"n": 1, "mean": mean, "std": None, "ci_lo": None, "ci_hi": None}
    from scipy.stats import t

    std = float(v.std(ddof=1))
    half = float(t.ppf(0.975, n - 1)) * std / math.sqrt(n)
    return {"n": n, "mean": mean, "std": std, "ci_lo": mean - half, "ci_hi": mean + half}


def band(curves: Sequence[tuple[np.ndarray, np.ndarray]], grid: np.ndarray) -> dict:
    """Mean and 95 % band of members' curves on a common strain grid.

    At each strain of ``grid``, the members whose curve spans it (from its first to its last
    point: a member that stopped early counts up to where it reached) enter, interpolated
    linearly; ``n`` says how many. The band is the 95 % confidence interval of the mean
    (:func:`interval95`); points with no member are left out.

    Returns
    -------
    dict
        Lists ``strain``, ``mean``, ``std``, ``lo``, ``hi``, ``n`` (None where undefined).
    """
    cols: list[np.ndarray] = []
    for x, y in curves:
        x, y = np.asarray(x, float), np.asarray(y, float)
        ok = np.isfinite(x) & np.isfinite(y)
        x, y = x[ok], y[ok]
        col = np.full(len(grid), np.nan)
        if len(x):
            order = np.argsort(x, kind="stable")
            x, y = x[order], y[order]
            inside = (grid >= x[0] - STRAIN_TOLERANCE) & (grid <= x[-1] + STRAIN_TOLERANCE)
            col[inside] = np.interp(grid[inside], x, y)
        cols.append(col)
    out: dict[str, list] = {k: [] for k in ("strain", "mean", "std", "lo", "hi", "n")}
    table = np.vstack(cols) if cols else np.zeros((0, len(grid)))
    for j, s in enumerate(grid):
        st = interval95(table[:, j].tolist())
        if st["n"] == 0:
            continue
        out["strain"].append(float(s))
        out["n"].append(st["n"])
        out["mean"].append(st["mean"])
        out["std"].append(st["std"])
        out["lo"].append(st["ci_lo"])
        out["hi"].append(st["ci_hi"])
    return out


def _state_grid(curves: Sequence[tuple[Sequence[float], Sequence[float]]]) -> np.ndarray:
    """The union of the members' state strains (one point per state)."""
    xs = np.unique(np.round(np.concatenate([np.asarray(x, float) for x, _ in curves]
                                           or [np.zeros(0)]), 9))
    return xs[np.isfinite(xs)]


def _loading_grid(curves: Sequence[tuple[np.ndarray, np.ndarray]]) -> np.ndarray:
    top = max((float(np.nanmax(x)) for x, _ in curves if len(x)), default=0.0)
    return np.linspace(0.0, top, CURVE_POINTS) if top > 0 else np.zeros(1)


# Curves of a member: (quantity, frequency MHz or None, direction or None) → (strain, value).
CurveId = tuple[str, float | None, str | None]
# What each curve quantity is, with its unit in the CSV and ensemble.json.
CURVE_LABELS = {
    "stress_MPa": "σ_macro (MPa)",
    "d_ave": "d_ave (fraction)",
    "dV_over_V": "dV/V (fraction, time of flight)",
    "d_macro": "d_macro (fraction, eq. 1)",
    "Vx_over_Vy": "Vx / Vy",
}


def member_curves(out: Path) -> dict[CurveId, tuple[list[float], list[float]]]:
    """A member's curves against the strain: σ and d_ave of its loading (``loading.h5``),
    dV/V of every probed frequency and direction, d_macro, Vx / Vy (``analysis.json``)."""
    curves: dict[CurveId, tuple[list[float], list[float]]] = {}
    ld = out / "loading.h5"
    if ld.is_file():
        import h5py

        with h5py.File(ld, "r") as f:
            c = f["curve"]
            on = loading_rows(c)             # the monotonic loading, not the cycles
            strain = c["strain"][()][on].tolist()
            from .store import macro_stress

            if "stress" in c:       # σ_macro, compression positive, whatever the file's sign
                curves[("stress_MPa", None, None)] = (strain, macro_stress(f)[on].tolist())
            if "d_ave" in c:
                curves[("d_ave", None, None)] = (strain, c["d_ave"][()][on].tolist())
    a = read_json(out / "analysis.json")
    axis = a.get("direction")
    for freq, rows in ((a.get("tof_frequency_MHz"), a.get("states", [])),
                       (a.get("doublet_frequency_MHz"), a.get("states_doublet_frequency", []))):
        if rows and freq is not None:
            curves[("dV_over_V", float(freq), axis)] = _columns(rows, "dV_over_V")
    if a.get("states") and a.get("tof_frequency_MHz") is not None:
        curves[("d_macro", float(a["tof_frequency_MHz"]), axis)] = _columns(a["states"],
                                                                           "d_macro")
    an = a.get("anisotropy", [])
    if an and a.get("tof_frequency_MHz") is not None:
        f0 = float(a["tof_frequency_MHz"])
        for d in ("x", "y"):
            curves.setdefault(("dV_over_V", f0, d), _columns(an, f"dV{d}_over_V{d}"))
        ratio = [dict(r, ratio=r["Vx_mps"] / r["Vy_mps"]) for r in an
                 if r.get("Vx_mps") and r.get("Vy_mps")]
        curves[("Vx_over_Vy", f0, None)] = _columns(ratio, "ratio")
    return {k: v for k, v in curves.items() if v[0]}


def _columns(rows: list[dict], key: str) -> tuple[list[float], list[float]]:
    pts = [(r["strain"], r[key]) for r in rows if r.get(key) is not None
           and r.get("strain") is not None]
    return [p[0] for p in pts], [p[1] for p in pts]


def gather_member(root: Path, m: Member, status: dict) -> dict:
    """One member's record for the report: its seed, sweep values, status and, where its
    report stage finished, its summary and curves."""
    out = member_dir(root, m.name)
    summ = read_json(out / "report" / "summary.json")
    rec: dict[str, Any] = {"name": m.name, "seed": m.seed, "sweep": dict(m.sweep),
                           "case": m.case, "status": status.get("status"),
                           "attempts": status.get("attempts"),
                           "stage": status.get("stage"), "reason": status.get("reason")}
    if summ:
        ls = summ.get("loading_status", {})
        rec["status"] = "finished" if ls.get("completed", True) else "stopped early"
        rec["strain_reached"] = ls.get("strain_reached")
        rec["summary"] = summ
        rec["curves"] = member_curves(out)
    elif rec["status"] in (None, "finished", "queued"):
        rec["status"] = "not run" if not out.is_dir() else "unfinished"
    return rec


def _case_table(records: list[dict]) -> list[dict]:
    """Per quantity of the paper's table: the paper's value and the members' statistics
    (display units of :func:`cemgran.report.comparison_rows`)."""
    from .report import PAPER

    rows = []
    for p in PAPER:
        vals = []
        for r in records:
            row = next((c for c in r["summary"].get("comparison", []) if c["key"] == p.key),
                       None)
            vals.append(None if row is None else row.get("run"))
        st = interval95(vals)
        paper = p.value * p.scale
        rel = None if st["mean"] is None or paper == 0 else (st["mean"] - paper) / abs(paper)
        rows.append({"key": p.key, "label": p.label, "where": p.where, "paper": paper,
                     **st, "rel_diff": rel})
    return rows


def _case_bands(records: list[dict]) -> dict[CurveId, dict]:
    ids: list[CurveId] = []
    for r in records:
        ids += [k for k in r["curves"] if k not in ids]
    out = {}
    for cid in ids:
        curves = [r["curves"][cid] for r in records if cid in r["curves"]]
        grid = _loading_grid(curves) if cid[1] is None and cid[0] in ("stress_MPa", "d_ave") \
            else _state_grid(curves)
        out[cid] = band(curves, grid)
    return out


def _fmt(v: float | None, digits: int = 4) -> str:
    return "—" if v is None else f"{v:.{digits}g}"


def _markdown(ens: Ensemble, cases: dict[str, list[dict]], tables: dict[str, list[dict]],
              figures: list[Path], root: Path) -> str:
    n_all = sum(len(v) for v in cases.values())
    lines = [f"# cemgran ensemble of '{ens.base.name}': {n_all} members against the paper", "",
             f"Seeds {_seed_text(ens.seeds)}"
             + ("; swept: " + "; ".join(f"{k} = {', '.join(_readable(x) for x in v)}"
                                       for k, v in ens.sweep.items()) if ens.sweep else "")
             + ".", "",
             "Per quantity, over the members whose report has it: n, the mean, the standard "
             "deviation (the spread of the members) and the 95 % confidence interval of the "
             "mean (Student's t, n - 1 degrees of freedom). A member whose loading stopped "
             "early has no value for the quantities beyond its last strain.", ""]
    for case, records in cases.items():
        done = [r for r in records if "summary" in r]
        early = [r for r in done if r["status"] == "stopped early"]
        lines += [f"## {case}" if case != "all" else "## All members", "",
                  f"{len(done)} of {len(records)} members reported"
                  + (f" ({len(early)} stopped early: "
                     + ", ".join(f"{r['name']} at ε = {100 * (r['strain_reached'] or 0):.3f} %"
                                 for r in early) + ")" if early else "") + ".", ""]
        if done:
            lines += ["| quantity | where | paper | n | mean | std | 95 % CI of the mean | "
                      "mean vs paper |", "|---|---|---:|---:|---:|---:|---|---:|"]
            for r in tables[case]:
                ci = "—" if r["ci_lo"] is None else f"[{r['ci_lo']:.4g}, {r['ci_hi']:.4g}]"
                rel = "—" if r["rel_diff"] is None else f"{100 * r['rel_diff']:+.1f} %"
                lines.append(f"| {r['label']} | {r['where']} | {r['paper']:.4g} | {r['n']} | "
                             f"{_fmt(r['mean'])} | {_fmt(r['std'], 3)} | {ci} | {rel} |")
            lines.append("")
        bad = [r for r in records if "summary" not in r]
        if bad:
            lines += ["Members without a report:", ""]
            for r in bad:
                why = (f" at stage {r['stage']}: {r['reason']}" if r.get("stage") else "")
                att = f" ({r['attempts']} attempts)" if r.get("attempts") else ""
                lines.append(f"- {r['name']}: {r['status']}{why}{att}")
            lines.append("")
    if figures:
        lines += ["## Figures", "",
                  "Mean (thick line) and 95 % confidence band of the mean over the members, "
                  "with every member's curve (thin); below, n: how many members reached "
                  "each strain.", ""]
        lines += [f"- [{p.name}]({p.relative_to(root)})" for p in figures]
        lines.append("")
    lines += ["Data: `ensemble.json` (every member's summary and status, the tables, the "
              "bands) and `ensemble.csv` (one row per member and quantity, or per member, "
              "curve and strain: `pandas.read_csv`).", ""]
    return "\n".join(lines)


def _seed_text(seeds: Sequence[int]) -> str:
    runs, start, prev = [], None, None
    for s in seeds:
        if start is None:
            start = prev = s
        elif s == prev + 1:
            prev = s
        else:
            runs.append((start, prev))
            start = prev = s
    if start is not None:
        runs.append((start, prev))
    return ",".join(f"{a}-{b}" if b > a else str(a) for a, b in runs)


def _write_csv(path: Path, ens: Ensemble, records: list[dict]) -> Path:
    """The tidy table: one row per member × quantity of the paper's table (display units of
    the table, ``strain`` empty) and per member × curve × strain (``label`` gives the
    unit)."""
    keys = list(ens.sweep)
    header = ["member", "seed", *keys, "status", "quantity", "label", "frequency_MHz",
              "direction", "strain", "value", "paper"]
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(header)
        for r in records:
            if "summary" not in r:
                continue
            head = [r["name"], r["seed"], *(_csv_value(r["sweep"][k]) for k in keys),
                    r["status"]]
            for c in r["summary"].get("comparison", []):
                w.writerow(head + [c["key"], c["label"], "", "", "",
                                   "" if c.get("run") is None else c["run"], c["paper"]])
            for (q, freq, d), (xs, ys) in r["curves"].items():
                for x, y in zip(xs, ys):
                    w.writerow(head + [q, CURVE_LABELS[q], "" if freq is None else freq,
                                       d or "", x, y, ""])
    tmp.replace(path)
    return path


def _csv_value(v: Any) -> Any:
    return json.dumps(v) if isinstance(v, (list, tuple, dict)) else v


def _figures(root: Path, bands: dict[str, dict[CurveId, dict]],
             records: dict[str, list[dict]]) -> list[Path]:
    """The band figures, each with one band per case (PNG and PDF in ``DIR/figures``)."""
    from .figures import ensemble as fe

    fdir = root / "figures"
    fdir.mkdir(exist_ok=True)
    made: list[Path] = []

    def members_of(cid: CurveId) -> dict[str, list]:
        return {case: [r["curves"][cid] for r in recs if cid in r.get("curves", {})]
                for case, recs in records.items()}

    def pick(cid: CurveId) -> dict[str, dict]:
        return {case: b[cid] for case, b in bands.items() if cid in b and b[cid]["strain"]}

    def save(fig, name: str) -> None:
        path = fdir / f"{name}.png"
        fig.savefig(path, dpi=150)
        fig.savefig(path.with_suffix(".pdf"))
        made.append(path)

    for q, name, maker in (("stress_MPa", "stress_strain", fe.stress_strain),
                           ("d_ave", "d_ave_strain", fe.d_ave_strain)):
        cid = (q, None, None)
        if pick(cid):
            save(maker(pick(cid), members=members_of(cid)), name)
    ids = sorted({cid for b in bands.values() for cid in b if cid[0] == "dV_over_V"},
                 key=lambda c: (c[1], c[2] or ""))
    if ids:
        save(fe.dvv_strain({(c[1], c[2]): pick(c) for c in ids},
                           members={(c[1], c[2]): members_of(c) for c in ids}), "dvv_strain")
    for q, name, maker in (("d_macro", "d_macro_strain", fe.d_macro_strain),
                           ("Vx_over_Vy", "anisotropy", fe.anisotropy)):
        ids = sorted({cid for b in bands.values() for cid in b if cid[0] == q},
                     key=lambda c: (c[1], c[2] or ""))
        if ids:
            save(maker(pick(ids[0]), members=members_of(ids[0]),
                       frequency_MHz=ids[0][1], direction=ids[0][2]), name)
    return made


def ensemble_report(root: str | Path, say: Callable[[str], None] | None = None) -> Path:
    """Gather the members of the ensemble in ``root`` and write its report.

    Per case (one combination of the swept values; ``all`` without a sweep):

    - the mean, standard deviation and 95 % confidence interval of the mean of every
      quantity of the paper's table (:data:`cemgran.report.PAPER`, from each member's
      ``report/summary.json``) beside the paper's value: ``ensemble.md``;
    - the bands (mean and 95 % interval over the members at each strain, with ``n``) of
      σ–ε, d_ave–ε, dV/V–ε per frequency and direction, d_macro–ε and Vx / Vy:
      ``figures/`` and ``ensemble.json``;
    - ``ensemble.json``: the definition, every member's status and summary, the tables and
      the bands; ``ensemble.csv``: the tidy data.

    A member enters once its report stage has finished, one whose loading stopped early
    with its curves up to where it reached. Reading takes no lock: a report made while the
    ensemble runs shows the members finished so far.

    Returns
    -------
    Path
        ``ensemble.md``.
    """
    root = Path(root)
    ens = require_ensemble(root)
    status = read_status(root)
    records = [gather_member(root, m, status.get(m.name, {})) for m in ens.members()]
    cases: dict[str, list[dict]] = {}
    for r in records:
        cases.setdefault(r["case"], []).append(r)
    reported = {c: [r for r in rs if "summary" in r] for c, rs in cases.items()}
    tables = {c: _case_table(rs) for c, rs in reported.items() if rs}
    bands = {c: _case_bands(rs) for c, rs in reported.items() if rs}
    figures = _figures(root, bands, reported) if any(bands.values()) else []
    data = {
        "definition": {"name": ens.base.name, "seeds": list(ens.seeds),
                       "sweep": _plain_sweep(ens.sweep),
                       "members": len(records)},
        "cases": [{"case": c, "sweep": rs[0]["sweep"], "members": [r["name"] for r in rs],
                   "reported": len(reported[c]), "table": tables.get(c, []),
                   "bands": [{"quantity": cid[0], "frequency_MHz": cid[1],
                              "direction": cid[2], "label": CURVE_LABELS[cid[0]], **b}
                             for cid, b in bands.get(c, {}).items()]}
                  for c, rs in cases.items()],
        "members": [{k: v for k, v in r.items() if k != "curves"} for r in records],
        "figures": [str(p.relative_to(root)) for p in figures],
    }
    atomic_write_text(root / "ensemble.json",
                      json.dumps(_finite(data), indent=1, default=float) + "\n")
    _write_csv(root / "ensemble.csv", ens, records)
    path = atomic_write_text(root / "ensemble.md", _markdown(ens, cases, tables, figures, root))
    if say is not None:
        n = sum(len(v) for v in reported.values())
        say(f"ensemble report: {n} of {len(records)} members reported → {path}")
    return path


def _finite(obj: Any) -> Any:
    """JSON-ready: non-finite floats to None (JSON has no NaN)."""
    if isinstance(obj, dict):
        return {k: _finite(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_finite(v) for v in obj]
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj
