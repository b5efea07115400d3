"""The whole run: pack → mesh → load → probe → measure → report, with a stage cache.

Each stage is keyed by a hash of the configuration sections it reads, of its source
files and of the key of the stage before it (as devito names its compiled operators): a stage whose
key is unchanged and whose outputs exist is skipped, so a second identical run
takes seconds and a changed ``[probe]`` section re-runs probing and measurement
only. Keys are recorded in ``DIR/stages.json`` only after a stage has finished, so
an interrupted stage is never mistaken for a finished one; ``resume=True`` lets the
loading stage continue from its last checkpoint.
"""

from __future__ import annotations

import hashlib
import importlib
import json
import shlex
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from . import __version__
from .config import RunConfig
from .progress import Reporter, format_duration
from .resources import ResourceMeter, StageResources, format_mib, kernel_peak_process_mib
from .rundir import RunLock, config_differences, read_run_config
from .store import atomic_write_text, digest


@dataclass(frozen=True)
class Stage:
    """One stage of the run.

    Attributes
    ----------
    name : str
        Stage name (``pack``, ``mesh``, ...).
    sections : tuple of str
        Config sections the stage reads (its cache key).
    outputs : tuple of str
        Files (relative to the run directory) that must exist for the stage to count as done.
    output_globs : tuple of str
        Patterns of further files the stage writes, whose number varies (the probes): those
        found when it finishes are checked like ``outputs`` afterwards.
    """

    name: str
    sections: tuple[str, ...]
    outputs: tuple[str, ...]
    output_globs: tuple[str, ...] = ()


STAGES = (
    Stage("pack", ("cell", "packing"), ("packing.h5",)),
    Stage("mesh", ("mesh",), ("mesh/loading.msh", "mesh/wave.msh", "mesh/labels.json")),
    Stage("load", ("beads", "bonds", "loading"), ("loading.h5",)),
    Stage("probe", ("probe",), (), ("probes/*/probe.h5",)),
    Stage("measure", ("dvv",), ("analysis.json",)),
    Stage("report", (), ("report/summary.json", "report/summary.md")),
)
STAGE_NAMES = tuple(s.name for s in STAGES)


# Seconds between two samples of the run's memory (cemgran.resources): a stage's peak
# lasting less can be missed; the paper-scale stages hold theirs for minutes.
RESOURCE_SAMPLE_S = 1.0
# Seconds between two records of the running stage's resources in DIR/attempt.json: what a
# kill -9 (or the machine stopping) loses of an attempt's figures.
ATTEMPT_RECORD_S = 30.0


class StageError(RuntimeError):
    """A stage failed: names the stage, the cause and how to resume."""


# The source files whose text makes each stage's result, relative to the project root:
# a change to any of them (a fix of the loading's Newton iteration, of the wave program,
# of a figure) makes the stage and the ones after it run again. Keys of the configuration
# alone would take a run made with older code as up to date, a loading that had stopped
# short included.
STAGE_SOURCES = {
    "pack": ("cemgran/packing.py",),
    "mesh": ("cemgran/meshing.py",),
    "load": ("cemgran/loading.py", "templates/quasistatic.edp.j2", "edp/*.idp",
             "edp/plugin/*.cpp"),
    "probe": ("cemgran/probing.py", "cemgran/probe_ahead.py", "templates/wave.edp.j2",
              "edp/*.idp"),
    "measure": ("cemgran/measure.py", "cemgran/dvv.py", "cemgran/traces.py",
                "cemgran/damage.py"),
    "report": ("cemgran/report.py", "cemgran/figures/__init__.py", "cemgran/figures/dvv.py",
               "cemgran/figures/loading.py", "cemgran/figures/packing.py",
               "cemgran/figures/probing.py", "cemgran/figures/report_figures.py"),
}


def source_digest(stage: str) -> str:
    """A digest of the text of the source files stage ``stage`` depends on."""
    from .freefem import EDP_DIR, PACKAGE_DIR, TEMPLATE_DIR

    # a checkout's top-level folders, or the installed package's own copies of them
    where = {"cemgran": PACKAGE_DIR, "templates": TEMPLATE_DIR, "edp": EDP_DIR}
    texts = {}
    for pattern in STAGE_SOURCES[stage]:
        top, rest = pattern.split("/", 1)
        for f in where[top].glob(rest):
            texts[f"{top}/{f.relative_to(where[top])}"] = f.read_text()
    return digest(dict(sorted(texts.items())))


def stage_keys(cfg: RunConfig) -> dict[str, str]:
    """The cache key of every stage: the configuration sections it reads, its source
    files (:data:`STAGE_SOURCES`) and the key of the stage before it."""
    keys: dict[str, str] = {}
    previous = digest({"cemgran": __version__})
    for stage in STAGES:
        payload = {"previous": previous, "sources": source_digest(stage.name),
                   **{s: cfg.section(s) for s in stage.sections}}
        if stage.name == "probe":
            payload["h_wave"] = cfg.mesh.h_wave
        previous = keys[stage.name] = digest(payload)[:16]
    return keys


def read_json(path: Path) -> dict:
    """A JSON table of the run directory; empty when missing or cut by a kill."""
    if not path.is_file():
        return {}
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError:
        return {}


def file_fingerprint(path: Path) -> dict:
    """Size (bytes) and sha256 of a file: what :func:`run_pipeline` checks an output by."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return {"size": path.stat().st_size, "sha256": h.hexdigest()}


def read_stage_records(out: Path) -> dict[str, dict]:
    """``DIR/stages.json``: stage -> ``{"key": ..., "outputs": {file: fingerprint}}``."""
    table = read_json(out / "stages.json")
    # a table written before outputs were fingerprinted holds the key alone
    return {k: ({"key": v, "outputs": None} if isinstance(v, str) else v)
            for k, v in table.items() if isinstance(v, (str, dict))}


def _record_done(out: Path, done: dict[str, dict]) -> None:
    atomic_write_text(out / "stages.json", json.dumps(done, indent=2) + "\n")


def _stage_outputs(stage: Stage, out: Path) -> list[str]:
    """The files of ``stage`` to fingerprint, relative to ``out``."""
    found = [o for o in stage.outputs if (out / o).is_file()]
    for pattern in stage.output_globs:
        found += sorted(str(p.relative_to(out)) for p in out.glob(pattern) if p.is_file())
    return found


def outputs_changed(stage: Stage, out: Path, record: dict) -> str | None:
    """Why ``stage``'s outputs no longer are those it finished with; None if they are.

    A missing output, or one whose size or sha256 differs from ``record["outputs"]`` (a
    truncated or overwritten file), makes the stage run again.
    """
    for o in stage.outputs:
        if not (out / o).exists():
            return f"{o} is missing"
    for name, fp in (record.get("outputs") or {}).items():
        path = out / name
        if not path.is_file():
            return f"{name} is missing"
        if path.stat().st_size != fp.get("size"):
            return f"{name} has changed size ({path.stat().st_size} bytes, {fp.get('size')} " \
                   "when the stage finished)"
        if file_fingerprint(path)["sha256"] != fp.get("sha256"):
            return f"{name} has changed content since the stage finished"
    return None


def _stage_function(name: str) -> Callable:
    """The function that runs stage ``name`` (imported lazily: stages are independent)."""
    module, func = {
        "pack": ("packing", "pack_stage"),
        "mesh": ("meshing", "mesh_stage"),
        "load": ("loading", "load_stage"),
        "probe": ("probing", "probe_all"),
        "measure": ("measure", "measure_stage"),
        "report": ("report", "report_stage"),
    }[name]
    return getattr(importlib.import_module(f"cemgran.{module}"), func)


def run_pipeline(cfg: RunConfig, out: str | Path, jobs: int = 1, resume: bool = False,
                 stages: tuple[str, ...] | None = None,
                 reporter: Reporter | None = None,
                 force: tuple[str, ...] = ()) -> dict[str, str]:
    """Run every stage that is not up to date.

    Parameters
    ----------
    cfg : RunConfig
        A validated configuration.
    out : path-like
        The run directory (created).
    jobs : int
        Probes run side by side.
    resume : bool
        Let the loading stage continue from its last checkpoint.
    stages : tuple of str, optional
        Run only up to these stages (default: all).
    reporter : Reporter, optional
        Where progress goes (default: the terminal and ``DIR/run.log``).
    force : tuple of str
        Stages to run even when their key is unchanged (``cemgran report`` re-measures:
        probes made since by ``cemgran probe`` do not change the probe stage's key).

    Returns
    -------
    dict
        Stage name → ``"ran"`` or ``"cached"`` (or ``"skipped"`` for pack on a block, and
        ``"stopped"`` for a loading stopped from outside: by its memory limit
        ``loading.memory_share`` or a kill; the later stages take what it reached, and a
        resumed run continues it).

    Raises
    ------
    RunDirError
        At once, when another process is writing ``out`` (:class:`cemgran.rundir.RunLock`).

    Notes
    -----
    ``cfg`` becomes the directory's ``config.toml`` (rewritten only when it differs); the
    stages it changes run again. The ``cemgran`` commands refuse another configuration's
    directory before they get here (:func:`cemgran.rundir.claim`).
    """
    out = Path(out)
    with RunLock(out):
        return _run_locked(cfg, out, jobs, resume, stages, reporter, force)


def _run_locked(cfg: RunConfig, out: Path, jobs: int, resume: bool,
                stages: tuple[str, ...] | None, reporter: Reporter | None,
                force: tuple[str, ...]) -> dict[str, str]:
    rep = reporter or Reporter(out / "run.log")
    current = read_run_config(out)
    if current is None or config_differences(current, cfg):
        atomic_write_text(out / "config.toml", cfg.to_toml())
    _report_blas(rep)
    keys = stage_keys(cfg)
    done = read_stage_records(out)
    status: dict[str, str] = {}
    wanted = stages or STAGE_NAMES
    t_run = time.monotonic()
    upstream_ran = False
    for stage in STAGES:
        if stage.name not in wanted:
            continue
        if stage.name == "pack" and cfg.packing.kind == "block":
            status[stage.name] = "skipped"
            continue
        record = done.get(stage.name)
        if (not upstream_ran and stage.name not in force and record is not None
                and record.get("key") == keys[stage.name]):
            changed = outputs_changed(stage, out, record)
            if changed is None:
                status[stage.name] = "cached"
                rep.info(f"{stage.name}: up to date (key {keys[stage.name]}), skipped")
                continue
            rep.info(f"{stage.name}: {changed}; it runs again")
        rep.info(f"{stage.name}: running")
        rep.start(stage.name)
        # A stage that re-runs invalidates every later one, whatever its key says.
        done.pop(stage.name, None)
        for later in STAGE_NAMES[STAGE_NAMES.index(stage.name):]:
            done.pop(later, None)
        _record_done(out, done)
        _recover_lost_attempt(out, rep)
        meter = ResourceMeter(RESOURCE_SAMPLE_S, progress_s=ATTEMPT_RECORD_S,
                              on_progress=lambda used, n=stage.name: _record_attempt(out, n,
                                                                                    used))
        try:
            with meter:
                final = _call_stage(stage.name, cfg, out, jobs=jobs, resume=resume,
                                    reporter=rep, probe_ahead="probe" in wanted)
        except (KeyboardInterrupt, SystemExit):   # Ctrl-C, or a kill (the CLI's SIGTERM)
            _record_unfinished(out, stage.name, meter.result)
            rep.info(f"{stage.name}: interrupted; continue with the same command and --resume")
            raise
        except Exception as exc:  # noqa: BLE001 - reported with the stage and the resume hint
            _record_unfinished(out, stage.name, meter.result)
            rep.info(f"{stage.name}: FAILED: {exc}")
            with open(out / "run.log", "a") as f:
                f.write(traceback.format_exc())
            raise StageError(
                f"stage '{stage.name}' failed: {exc}\n"
                f"The run directory {out} is kept (log: {out / 'run.log'}). After fixing the "
                f"cause, resume with: cemgran run --out {shlex.quote(str(out))} --resume") from exc
        if not final:
            _record_unfinished(out, stage.name, meter.result)
            status[stage.name] = "stopped"
            upstream_ran = True
            rep.info(f"{stage.name}: stopped after {format_duration(rep.elapsed(stage.name))}; "
                     f"the run goes on with what it reached, and `cemgran run --out "
                     f"{shlex.quote(str(out))} --resume` continues it")
            continue
        done[stage.name] = {"key": keys[stage.name],
                            "outputs": {o: file_fingerprint(out / o)
                                        for o in _stage_outputs(stage, out)}}
        _record_done(out, done)
        r, attempts = _record_resources(out, stage.name, meter.result, resumed=resume)
        status[stage.name] = "ran"
        upstream_ran = True
        over = (f"over {attempts} attempts: wall {format_duration(r.wall_s)}, "
                if attempts > 1 else "")
        rep.info(f"{stage.name}: done in {format_duration(rep.elapsed(stage.name))} "
                 f"({over}CPU {format_duration(r.cpu_s)}, peak memory "
                 f"{format_mib(r.peak_tree_mib)} in all, {format_mib(r.peak_process_mib)} "
                 "in one process)")
    rep.info(f"run: finished in {format_duration(time.monotonic() - t_run)}; "
             f"largest process {format_mib(kernel_peak_process_mib())}; "
             f"report in {out / 'report'}")
    return status


def read_resources(out: str | Path) -> dict[str, dict]:
    """``DIR/resources.json``: stage → its last run's :class:`StageResources` (as a dict),
    ``attempts`` and ``finished`` (epoch s); stages never run here are absent. Under
    ``UNFINISHED``, if any, the attempts of stages interrupted or failed since."""
    return read_json(Path(out) / "resources.json")


# The key of resources.json under which interrupted or failed attempts wait for the
# resumed run that finishes their stage.
UNFINISHED = "unfinished"
# The running stage's resources so far (ATTEMPT_RECORD_S): found at the start of a stage,
# it is an attempt that ended without a word (kill -9, the machine stopping).
ATTEMPT_FILE = "attempt.json"


def _record_attempt(out: Path, name: str, used: StageResources) -> None:
    """Write what the running attempt of stage ``name`` has used so far."""
    try:
        atomic_write_text(out / ATTEMPT_FILE, json.dumps(
            {"stage": name, **used.as_dict(), "updated": round(time.time(), 1)}) + "\n")
    except OSError:              # a full disk: the attempt goes on without its record
        pass


def _recover_lost_attempt(out: Path, rep: Reporter) -> None:
    """Keep, as unfinished, the attempt a kill -9 left in ``DIR/attempt.json``."""
    path = out / ATTEMPT_FILE
    try:
        last = json.loads(path.read_text())
        name = last.pop("stage")
        last.pop("updated", None)
        used = StageResources(**last)
    except FileNotFoundError:
        return
    except (ValueError, KeyError, TypeError):     # unreadable: nothing to recover
        path.unlink(missing_ok=True)
        return
    rep.info(f"{name}: an earlier attempt ended without a word (kill -9, or the machine "
             f"stopped); it is counted to its last record: wall "
             f"{format_duration(used.wall_s)}, CPU {format_duration(used.cpu_s)}")
    _record_unfinished(out, name, used)


def _record_unfinished(out: Path, name: str, used: StageResources) -> None:
    """Keep what an interrupted, failed or killed attempt of a stage used, for its
    resumption (a kill -9's to its last record in ``DIR/attempt.json``)."""
    table = read_resources(out)
    table.setdefault(UNFINISHED, {}).setdefault(name, []).append(used.as_dict())
    atomic_write_text(out / "resources.json", json.dumps(table, indent=2) + "\n")
    (out / ATTEMPT_FILE).unlink(missing_ok=True)


def _record_resources(out: Path, name: str, used: StageResources,
                      resumed: bool = False) -> tuple[StageResources, int]:
    """Record a finished stage; a resumed one also counts its earlier unfinished attempts
    (times summed, peaks the largest), which a run started over discards. Returns what
    was recorded and over how many attempts."""
    table = read_resources(out)
    earlier = table.get(UNFINISHED, {}).pop(name, [])
    if not table.get(UNFINISHED):
        table.pop(UNFINISHED, None)
    total = used
    if resumed and earlier:
        total = StageResources.combined([StageResources(**e) for e in earlier] + [used])
    attempts = 1 + (len(earlier) if resumed else 0)
    table[name] = {**total.as_dict(), "attempts": attempts, "finished": round(time.time(), 1)}
    atomic_write_text(out / "resources.json", json.dumps(table, indent=2) + "\n")
    (out / ATTEMPT_FILE).unlink(missing_ok=True)
    return total, attempts


def _report_blas(rep: Reporter) -> None:
    """Say which BLAS FreeFEM's factorisations use; warn about the slow reference one."""
    from .freefem import blas_library

    lib = blas_library()
    if lib is None:
        return
    if Path(lib).parent.name == "blas":      # Debian's libblas3
        rep.info(f"WARNING: FreeFEM uses the reference BLAS ({lib}); factorisations are "
                 "faster with OpenBLAS (15-20 % on the paper wave matrices, up to twice on "
                 "larger fronts): make install (or apt-get install "
                 "libopenblas0-serial)")
    else:
        rep.info(f"BLAS: {lib}")


def _call_stage(name: str, cfg: RunConfig, out: Path, jobs: int, resume: bool,
                reporter: Reporter, probe_ahead: bool = False) -> bool:
    """Run stage ``name``; False when its result is not final (a loading stopped from
    outside, by its memory limit or a kill), so that a resumed run runs it again."""
    func = _stage_function(name)
    final = True
    if name == "load":
        from .loading import LoadingIncomplete, program_step_count
        from .probe_ahead import ProbeAhead

        # the progress counts program steps: the strain goes back inside a cycle
        total = program_step_count(cfg)
        # The loading takes one core: the others probe its states as they are written.
        ahead = None
        if probe_ahead and jobs > 1:
            from .loading import states_kept_on_resume

            # a resumed loading's states up to its checkpoint are final: probe them now
            kept = states_kept_on_resume(cfg, out) if resume else []
            ahead = ProbeAhead(cfg, out, jobs - 1, log=reporter.info, kept=kept)
        try:
            func(cfg, out, resume=resume, progress=reporter.callback("load", "step", total))
        except LoadingIncomplete as exc:
            # What was reached is probed and reported; the report says where it stopped.
            reporter.info(f"load: WARNING: {exc}. The run goes on with the states reached.")
            # Stopped from outside: the stage is not done, a resumed run continues it.
            final = not exc.resumable
        except (KeyboardInterrupt, SystemExit):
            if ahead is not None:       # interrupted: the running probes are not waited for
                ahead.abort()
                ahead = None
            raise
        finally:
            if ahead is not None:
                outcome = ahead.finish()
                done = sum(v == "done" for v in outcome.values())
                reporter.info(f"probe ahead: {done} probes made during the loading")
    elif name == "probe":
        func(cfg, out, jobs=jobs, progress=reporter.callback("probe", "step", "nt"))
    elif name in ("measure", "report"):
        func(cfg, out, reporter=reporter)
    else:
        func(cfg, out)
    return final
