"""The ``cemgran`` command: a sub-command per stage, plus ``config``, ``render``, ``dvv``, ``run``.

Every command that builds a configuration takes ``--preset``, ``--config FILE`` and
repeated ``--set dotted.key=value``; the configuration is validated before anything
is computed, and a bad value is reported with its key, value and allowed range.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import sys
from collections.abc import Iterator
from pathlib import Path

from . import __version__
from .config import (
    DEFAULT_PRESET,
    PRESETS,
    RUN_NAME_RE,
    ConfigError,
    RunConfig,
    load_config,
    validate,
)
from .rundir import RunDirError, RunLock, claim, require_run
from .store import atomic_write_text


def _config_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--preset", choices=PRESETS, default=None,
                   help=f"starting preset (default: the run directory's config.toml, else "
                   f"{DEFAULT_PRESET}; paper and paper-x take hours and run only when named)")
    p.add_argument("--config", metavar="FILE", help="TOML file (any subset of keys)")
    p.add_argument("--set", metavar="KEY=VALUE", action="append", default=[],
                   dest="overrides", help="override one key, e.g. packing.seed=3 (repeatable)")


def _out_arg(p: argparse.ArgumentParser, required: bool = True, creates: bool = True) -> None:
    p.add_argument("--out", metavar="DIR", required=required, type=Path,
                   help="run directory (created)" if creates else
                   "run directory (an existing run: made by cemgran run, pack or mesh)")


def _force_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument("--force", action="store_true",
                   help="where --out holds a run of another configuration, move its files "
                   "aside (to DIR.superseded-<time>) and start this one; nothing is deleted")


def _jobs(text: str) -> int:
    """``--jobs``: the number of FreeFEM processes run side by side, 1 to 64."""
    try:
        n = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
    if not 1 <= n <= 64:
        raise argparse.ArgumentTypeError(f"{n} is out of range: 1 to 64 processes")
    return n


def build_config(args: argparse.Namespace, run_dir: Path | None = None) -> RunConfig:
    """The validated configuration of a command's arguments.

    Without ``--preset`` and ``--config``, a run directory's own ``config.toml`` (written
    by an earlier command) is the starting point, so stage commands on one directory agree;
    without one either, the ``small`` preset. That directory is ``run_dir`` if given, else
    ``--out``.
    """
    path = args.config
    out = run_dir if run_dir is not None else getattr(args, "out", None)
    if path is None and args.preset is None and out is not None \
            and (Path(out) / "config.toml").is_file():
        path = Path(out) / "config.toml"
    return load_config(args.preset, path, args.overrides)


def _say(message: str) -> None:
    """A message of the command itself, on stderr (before any reporter runs)."""
    print(f"cemgran: {message}", file=sys.stderr)


@contextlib.contextmanager
def writing(args: argparse.Namespace, creates: bool) -> Iterator[RunConfig]:
    """Hold the run directory ``--out`` for a command that writes it; yields the config.

    A command that needs an existing run (``creates`` false) refuses a directory that is
    not one, and creates nothing. The directory is locked (:class:`RunLock`: a second
    writer is refused at once), and a configuration other than the directory's is refused
    unless ``--force`` (:func:`claim`).
    """
    out = args.out
    if not creates:
        require_run(out)
    cfg = build_config(args)
    with RunLock(out, log=_say):
        claim(out, cfg, force=getattr(args, "force", False), log=_say)
        if not (out / "config.toml").is_file():
            atomic_write_text(out / "config.toml", cfg.to_toml())
        yield cfg


# -q / -v of the command line (cemgran.progress.Reporter's verbosity).
VERBOSITY = {"quiet": 0, "normal": 1, "verbose": 2}
_verbosity = VERBOSITY["normal"]


def _reporter(out: Path):
    """The reporter of a command on run directory ``out`` (a context manager: inside it,
    the library's log messages go to the terminal and to ``out/run.log``)."""
    from .progress import Reporter

    return Reporter(out / "run.log", verbosity=_verbosity)


# ----------------------------------------------------------------------------- commands


def cmd_config(args) -> int:
    cfg = build_config(args)
    sys.stdout.write(cfg.to_toml())
    return 0


def cmd_pack(args) -> int:
    from .packing import pack_stage

    with writing(args, creates=True) as cfg, _reporter(args.out):
        path = pack_stage(cfg, args.out)
    print(f"packing written to {path}")
    return 0


def cmd_mesh(args) -> int:
    from .meshing import mesh_stage

    with writing(args, creates=True) as cfg, _reporter(args.out):
        mesh_stage(cfg, args.out)
    print(f"meshes written to {args.out / 'mesh'} (report: {args.out / 'mesh' / 'report.json'})")
    return 0


def cmd_load(args) -> int:
    from .loading import LoadingIncomplete, load_stage, program_step_count

    with writing(args, creates=False) as cfg, _reporter(args.out) as rep:
        try:
            path = load_stage(cfg, args.out, resume=args.resume,
                              progress=rep.callback("load", "step", program_step_count(cfg)))
        except LoadingIncomplete as exc:
            print(f"cemgran: {exc}", file=sys.stderr)
            return 3
    print(f"loading written to {path}")
    return 0


def cmd_probe(args) -> int:
    import dataclasses

    from .probing import probe_all, probe_stage

    if args.state not in (None, "all") and not RUN_NAME_RE.fullmatch(args.state):
        raise ConfigError("--state", args.state, "a state name such as initial or e0.0051")
    with writing(args, creates=False) as cfg, _reporter(args.out) as rep:
        if args.state == "all" or args.frequency is None or args.direction is None:
            probe = cfg.probe
            if args.frequency is not None:
                probe = dataclasses.replace(probe, frequencies_MHz=(args.frequency,))
            if args.direction is not None:
                probe = dataclasses.replace(probe, directions=(args.direction,))
            if args.state not in (None, "all"):
                probe = dataclasses.replace(probe, states=(args.state,))
            if args.polarisation is not None:
                probe = dataclasses.replace(probe, polarisations=(args.polarisation,))
            # the options are checked as the config's own keys would be
            cfg = validate(dataclasses.replace(cfg, probe=probe))
            paths = probe_all(cfg, args.out, jobs=args.jobs,
                              progress=rep.callback("probe", "step", "nt"))
        else:
            validate(dataclasses.replace(cfg, probe=dataclasses.replace(
                cfg.probe, frequencies_MHz=(args.frequency,), directions=(args.direction,))))
            paths = [probe_stage(cfg, args.out, args.state, args.frequency, args.direction,
                                 progress=rep.callback("probe", "step", "nt"),
                                 polarisation=args.polarisation or "P")]
    for p in paths:
        print(f"probe written to {p}")
    return 0


def cmd_dvv(args) -> int:
    from .dvv import measure_pair
    from .traces import read_stream

    own = {"stretching": ("max_stretch", "no_filter", "allow_low_cc"),
           "mwcs": ("window", "step", "max_shift", "on_max_shift")}
    other = "mwcs" if args.method == "stretching" else "stretching"
    given = [k for k in own[other] if getattr(args, k) not in (None, False)]
    if given:
        opt = "--" + given[0].replace("_", "-")
        print(f"cemgran dvv: {opt} applies to --method {other} only, not {args.method}",
              file=sys.stderr)
        return 2

    def _one(path: str):
        st = read_stream(path, summed=args.receiver is None)
        if args.receiver is not None:
            if not 0 <= args.receiver < len(st):
                raise ValueError(f"--receiver {args.receiver} is out of range: {path} holds "
                                 f"{len(st)} traces")
            return st[args.receiver]
        if len(st) != 1:
            raise ValueError(f"{path} holds {len(st)} traces; pick one with --receiver N")
        return st[0]

    ref, cur = _one(args.ref), _one(args.cur)
    params = dict(tmin=args.tmin, tmax=args.tmax, fmin=args.fmin, fmax=args.fmax)
    if args.method == "stretching":
        params.update(max_stretch=args.max_stretch, prefilter=not args.no_filter)
    else:
        params.update(window=args.window, step=args.step, max_dt=args.max_shift,
                      on_max_shift=args.on_max_shift)
    result = measure_pair(ref, cur, method=args.method, units=args.units,
                          trim=not args.no_trim, definition=args.definition,
                          allow_low_cc=args.allow_low_cc,
                          **{k: v for k, v in params.items() if v is not None})
    d = result.to_dict(details=args.details)
    if args.json:
        print(json.dumps(d, indent=2))
        return 0
    quality = (f"cc = {d['cc']:.4f}" if d.get("cc") is not None
               else f"coherence = {d.get('coherence') or float('nan'):.4f}")
    print(f"dv/v = {100 * d['dvv']:+.4f} % ± {100 * d['error']:.4f} % "
          f"({args.method}, {quality}, definition {d['definition']}: "
          f"{d['definition_formula']})")
    prm = d["params"]
    u = prm["units"]
    if prm.get("trimmed"):
        tr = prm["trimmed"]
        print(f"trimmed to the common span of {tr['samples']} samples: ref [{tr['ref'][0]}, "
              f"{tr['ref'][1]}) of {tr['ref_npts']}, cur [{tr['cur'][0]}, {tr['cur'][1]}) of "
              f"{tr['cur_npts']}")
    if args.method == "mwcs":
        print(f"window {prm['window']:.4g} {u['time']}, step {prm['step']:.4g} {u['time']}, "
              f"band {prm['fmin']:.4g}-{prm['fmax']:.4g} {u['frequency']}, largest shift "
              f"{prm['max_dt']:.4g} {u['time']}"
              + ("; the current windows followed delays beyond it"
                 if result.details.get("widened") else ""))
    for key, how in prm.get("defaults", {}).items():
        print(f"default {key}: {how}")
    return 0


def cmd_render(args) -> int:
    name = Path(args.template).name
    if not RUN_NAME_RE.fullmatch(args.state):
        raise ConfigError("--state", args.state, "a state name such as initial or e0.0051")
    if args.out.is_dir():
        raise ConfigError("--out", str(args.out),
                          f"the program's file, e.g. {args.out / name.removesuffix('.j2')}")
    run_dir = args.run_dir or args.out.parent
    cfg = build_config(args, run_dir)
    if name.startswith("quasistatic"):
        from .loading import render_program

        path, sha = render_program(cfg, run_dir, out=args.out)
    elif name.startswith("wave"):
        from .probing import render_program

        path, sha = render_program(cfg, run_dir, state=args.state, frequency_MHz=args.frequency,
                                   direction=args.direction, out=args.out)
    else:
        raise ConfigError("TEMPLATE", args.template, "quasistatic.edp.j2 or wave.edp.j2")
    print(f"{path} (sha256 {sha[:12]}); run it with: cd {path.parent} && FreeFem++ -nw {path.name}")
    return 0


def cmd_run(args) -> int:
    from .pipeline import run_pipeline

    with writing(args, creates=True) as cfg, _reporter(args.out) as rep:
        status = run_pipeline(cfg, args.out, jobs=args.jobs, resume=args.resume, reporter=rep)
    print("stages: " + ", ".join(f"{k} {v}" for k, v in status.items()))
    print(f"report: {args.out / 'report' / 'summary.md'}")
    return 0


def cmd_report(args) -> int:
    from .pipeline import run_pipeline

    with writing(args, creates=False) as cfg, _reporter(args.out) as rep:
        run_pipeline(cfg, args.out, stages=("measure", "report"), reporter=rep,
                     force=("measure", "report"))
    print(f"report: {args.out / 'report' / 'summary.md'}")
    return 0


def cmd_export(args) -> int:
    """Export a run's probes or loading states; read-only on the run (takes no lock)."""
    from .export import export_run

    require_run(args.run_dir)
    try:
        files = export_run(args.run_dir, args.format, state=args.state,
                           receivers=args.receivers, out=args.out)
    except ValueError as exc:      # a state, receivers or run content the export cannot use
        _say(f"export: {exc}")
        return 2
    out = (args.out or args.run_dir / "export") / args.format
    print(f"{len(files)} file{'s' if len(files) != 1 else ''} in {out} (list: "
          f"{out / 'export.json'})")
    return 0


def cmd_ensemble(args) -> int:
    from .ensemble import define, read_definition, run_ensemble

    if args.scheduler and args.workers:
        raise ConfigError("--workers", args.workers, "no value with --scheduler (the "
                          "workers are the scheduler's)")
    stored = read_definition(args.out)
    asked = (args.preset, args.config, args.overrides, args.seeds, args.sweep)
    if stored is not None and not any(asked):
        ens = stored            # `cemgran ensemble --out DIR --resume`: the definition there
    else:
        if args.seeds is None:
            raise ConfigError("--seeds", None, "the seeds of a new ensemble, e.g. 1-20 or "
                              "1,3,5")
        # without --preset and --config, the base the directory's ensemble started from
        base = stored.base if stored is not None and args.preset is None \
            and args.config is None else None
        ens = define(args.preset, args.config, args.overrides, args.seeds, args.sweep,
                     base=base)
    outcome = run_ensemble(ens, args.out, scheduler=args.scheduler, workers=args.workers,
                           resume=args.resume,
                           say=None if _verbosity else (lambda line: None))
    stopped = (f"{len(outcome.stopped)} stopped from outside (--resume continues them), "
               if outcome.stopped else "")
    print(f"members: {len(outcome.finished)} finished, {len(outcome.skipped)} finished "
          f"before, {stopped}{len(outcome.failed)} failed")
    for name, (stage, reason) in outcome.failed.items():
        print(f"  {name}: failed at stage {stage}: {reason}")
    print(f"report: {outcome.report}")
    return 1 if outcome.failed else 0


def cmd_ensemble_report(args) -> int:
    from .ensemble import ensemble_report

    print(f"report: {ensemble_report(args.dir)}")
    return 0


# ----------------------------------------------------------------------------- parser


def make_parser() -> argparse.ArgumentParser:
    """The argument parser of the ``cemgran`` command."""
    parser = argparse.ArgumentParser(
        prog="cemgran", formatter_class=_Help,
        description="Damage and elastic wave velocity in 2D cemented granular media: "
        "packing, gmsh meshes, FreeFEM loading and probing, dv/v.")
    parser.add_argument("--version", action="version", version=f"cemgran {__version__}")
    _verbosity_args(parser, "normal")
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("config", help="print the full configuration as TOML")
    _config_args(p)
    p.set_defaults(func=cmd_config, out=None)

    p = sub.add_parser("pack", help="generate the bead packing and its bonds (packing.h5)")
    _config_args(p)
    _out_arg(p)
    _force_arg(p)
    p.set_defaults(func=cmd_pack)

    p = sub.add_parser("mesh", help="mesh beads and bonds with gmsh (mesh/*.msh)")
    _config_args(p)
    _out_arg(p)
    _force_arg(p)
    p.set_defaults(func=cmd_mesh)

    p = sub.add_parser("load", help="quasi-static edometric loading in FreeFEM (loading.h5)")
    _config_args(p)
    _out_arg(p, creates=False)
    p.add_argument("--resume", action="store_true", help="continue from the last checkpoint")
    p.set_defaults(func=cmd_load)

    p = sub.add_parser("probe", help="elastic wave probing of stored states in FreeFEM")
    _config_args(p)
    _out_arg(p, creates=False)
    p.add_argument("--state", default="all", help="state name (initial, e0.0051, ...) or all")
    p.add_argument("--frequency", type=float, metavar="MHZ", help="pulse frequency, MHz")
    p.add_argument("--direction", choices=("x", "y"), help="probing axis")
    p.add_argument("--polarisation", choices=("P", "S"),
                   help="pulse: P (normal overstress) or S (tangential; docs/shear-waves.md);"
                        " default: the config's probe.polarisations, P for one probe")
    p.add_argument("--jobs", type=_jobs, default=1, help="probes run side by side")
    p.set_defaults(func=cmd_probe)

    p = sub.add_parser("dvv", help="dv/v between two traces (probe.h5, cemgran exports, or "
                       "any file obspy reads)", description="dv/v of CUR with respect to REF "
                       "(positive: CUR is faster). Definitions, defaults and checks: "
                       "docs/dvv.md.")
    p.add_argument("ref", help="reference trace file")
    p.add_argument("cur", help="current trace file")
    p.add_argument("--method", choices=("stretching", "mwcs"), default="stretching")
    p.add_argument("--units", choices=("s", "us"), default=None,
                   help="unit of the time options (frequencies in Hz with s, MHz with us); "
                   "default: us for cemgran files (probe.h5 and its exports), else s")
    for name, what in (("tmin", "start of the lapse-time window"),
                       ("tmax", "end of the lapse-time window (0: end of record)"),
                       ("fmin", "lowest frequency (stretching: band-pass and error; "
                        "MWCS: the phase fit; default for a probe: 0.5 × its frequency)"),
                       ("fmax", "highest frequency (default for a probe: 1.5 × its "
                        "frequency)"),
                       ("window", "MWCS window length (default: 3 periods of fmin)"),
                       ("step", "MWCS window step (default: half the window)")):
        p.add_argument(f"--{name}", type=float, help=what)
    p.add_argument("--max-shift", type=float, dest="max_shift",
                   help="MWCS: largest delay searched in a window (default: a quarter of "
                   "the window)")
    p.add_argument("--on-max-shift", choices=("widen", "error"), default=None,
                   dest="on_max_shift", help="MWCS: a delay beyond the largest shift makes "
                   "the current windows follow it (widen, default) or is an error")
    p.add_argument("--max-stretch", type=float, dest="max_stretch",
                   help="stretching: largest |dv/v| searched (default 0.05)")
    p.add_argument("--no-filter", action="store_true", dest="no_filter",
                   help="stretching: do not band-pass the records with --fmin/--fmax "
                   "(they are, by default: Butterworth, 4 corners, zero phase)")
    p.add_argument("--allow-low-cc", action="store_true", dest="allow_low_cc",
                   help="stretching: accept a correlation after stretching below 0.5")
    p.add_argument("--definition", choices=("ratio", "log", "dt_over_t", "dt_over_t_mid"),
                   default="ratio", help="ratio: v_cur/v_ref - 1 (default); log: "
                   "ln(v_cur/v_ref) (SeisMIC); dt_over_t: -dt/t (MSNoise); dt_over_t_mid: "
                   "-dt/t at the midpoint lapse time")
    p.add_argument("--no-trim", action="store_true", dest="no_trim",
                   help="records of different spans are an error (default: both are cut "
                   "to their common span, and the cut is reported)")
    p.add_argument("--receiver", type=int, help="receiver index in a multi-trace file "
                   "(default: a probe.h5 is summed over its receivers)")
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    p.add_argument("--details", action="store_true",
                   help="include per-window / per-trial arrays in the JSON")
    p.set_defaults(func=cmd_dvv)

    p = sub.add_parser("render", help="render a FreeFEM program to run by hand")
    p.add_argument("template", help="quasistatic.edp.j2 or wave.edp.j2")
    _config_args(p)
    p.add_argument("--out", metavar="FILE", required=True, type=Path,
                   help="the program to write, e.g. RUN/loading/quasistatic.edp (its "
                   "directory is created, the macro libraries copied beside it)")
    p.add_argument("--run-dir", type=Path, help="run directory whose files (mesh, "
                   "config.toml) it reads (default: the program's directory)")
    p.add_argument("--state", default="initial", help="(wave) state to probe")
    p.add_argument("--frequency", type=float, default=0.15, help="(wave) MHz")
    p.add_argument("--direction", choices=("x", "y"), default="y", help="(wave) axis")
    p.set_defaults(func=cmd_render)

    p = sub.add_parser("run", help="the whole pipeline: pack, mesh, load, probe, measure, report")
    _config_args(p)
    _out_arg(p)
    _force_arg(p)
    p.add_argument("--jobs", type=_jobs, default=1, help="probes run side by side")
    p.add_argument("--resume", action="store_true",
                   help="continue an interrupted run from its last checkpoint")
    p.set_defaults(func=cmd_run)

    p = sub.add_parser("report", help="(re)make the measurements and the report of a run")
    _config_args(p)
    _out_arg(p, creates=False)
    p.set_defaults(func=cmd_report)
    p = sub.add_parser("ensemble", help="many runs, over seeds and swept values, scheduled "
                       "by Dask; then their report", description="Every member (a seed crossed "
                       "with one value of every swept key) is a run in DIR/members/<name>/, "
                       "with its own stage cache. Finished members are never run again; a "
                       "member that fails is retried once, then reported. docs/ensemble.md.")
    _config_args(p)
    p.add_argument("--seeds", metavar="LIST", help="packing seeds: 1-20, 1,3,5 or 1-4,10 "
                   "(required for a new ensemble)")
    p.add_argument("--sweep", metavar="KEY=V1,V2,...", action="append", default=[],
                   help="values of a config key, read as TOML (arrays in brackets: "
                   "probe.frequencies_MHz=[0.75],[1.5]); repeatable: the members cross them")
    p.add_argument("--out", metavar="DIR", required=True, type=Path,
                   help="ensemble directory (created; holds ensemble.toml and members/)")
    p.add_argument("--scheduler", metavar="ADDRESS",
                   help="a running Dask scheduler, e.g. tcp://10.0.0.5:8786 (default: a local "
                   "cluster of single-threaded workers)")
    p.add_argument("--workers", type=_jobs, default=None,
                   help="workers of the local cluster, one member each (default: one per "
                   "core)")
    p.add_argument("--resume", action="store_true",
                   help="let the members' interrupted loadings go on from their checkpoints")
    p.set_defaults(func=cmd_ensemble)

    p = sub.add_parser("ensemble-report", help="(re)make the report of an ensemble: tables "
                       "and band figures against the paper")
    p.add_argument("dir", type=Path, help="the ensemble directory")
    p.set_defaults(func=cmd_ensemble_report, out=None)
    p = sub.add_parser("export", help="a run's traces as MiniSEED, SAC or ASDF, its states and "
                       "snapshots as ParaView series", description="Reads a finished run "
                       "(no lock: it may run beside a writer) and writes OUT/FORMAT/. MiniSEED "
                       "and SAC keep the rescaled time base (one file second = one real µs, "
                       "said in a <file>.json sidecar and in SAC's user0); ASDF is in real "
                       "seconds with the run's provenance. docs/outputs.md.")
    p.add_argument("run_dir", type=Path, help="the run directory")
    p.add_argument("--format", required=True, choices=("mseed", "sac", "asdf", "vtu"),
                   help="mseed, sac, asdf: the probes' traces; vtu: the loading states "
                   "(states.pvd, time = strain) and the wave snapshots (time in µs)")
    p.add_argument("--state", default=None, help="only this state (initial, e0.0040 ...)")
    p.add_argument("--receivers", choices=("all", "summed"), default=None,
                   help="every receiver's trace, or the summed trace (default all; not "
                   "for vtu)")
    p.add_argument("--out", metavar="DIR", type=Path, default=None,
                   help="output directory (default RUN_DIR/export)")
    p.set_defaults(func=cmd_export)
    for name, p in sub.choices.items():
        p.formatter_class = _Help
        p.epilog = "examples:\n" + "\n".join(f"  {e}" for e in EXAMPLES.get(name, ()))
        _verbosity_args(p, argparse.SUPPRESS)
    return parser


# Every command's help ends with examples of it.
EXAMPLES = {
    "config": ("cemgran config --preset paper > paper.toml",
               "cemgran config --preset small --set packing.seed=3"),
    "pack": ("cemgran pack --preset small --out runs/s1",
             "cemgran pack --preset paper --set packing.seed=2 --out runs/paper-seed2"),
    "mesh": ("cemgran mesh --out runs/s1   # after cemgran pack",),
    "load": ("cemgran load --out runs/s1", "cemgran load --out runs/s1 --resume"),
    "probe": ("cemgran probe --out runs/s1 --jobs 2",
              "cemgran probe --out runs/s1 --state e0.0040 --frequency 1.5 --direction y",
              "cemgran probe --out runs/s1 --polarisation S --frequency 0.75"),
    "dvv": ("cemgran dvv runs/s1/probes/initial-1.5-y/probe.h5 "
            "runs/s1/probes/e0.0040-1.5-y/probe.h5",
            "cemgran dvv ref.mseed cur.mseed --method mwcs --fmin 2 --fmax 8 --json"),
    "render": ("cemgran render quasistatic.edp.j2 --run-dir runs/s1 --out hand/quasistatic.edp",),
    "run": ("cemgran run --preset small --out runs/demo --jobs 2",
            "cemgran run --preset paper --out runs/paper --jobs 2",
            "cemgran run --out runs/paper --resume     # go on after an interruption"),
    "report": ("cemgran report --out runs/demo",),
    "export": ("cemgran export runs/demo --format asdf",
               "cemgran export runs/demo --format mseed --receivers summed --state e0.0040",
               "cemgran export runs/demo --format vtu --out /tmp/paraview"),
    "ensemble": ("cemgran ensemble --preset paper --seeds 1-20 --out runs/paper-ens",
                 "cemgran ensemble --preset small --seeds 1-5 --sweep bonds.yield_MPa=120,150 "
                 "--out runs/yield --workers 2",
                 "cemgran ensemble --out runs/paper-ens --resume     # after an interruption",
                 "cemgran ensemble --preset paper --seeds 1-50 --out runs/big "
                 "--scheduler tcp://10.0.0.5:8786"),
    "ensemble-report": ("cemgran ensemble-report runs/paper-ens",),
}


class _Help(argparse.RawDescriptionHelpFormatter):
    """Help that shows every option's default value and keeps the examples' line breaks."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        default = action.default
        if "default" in text or default in (None, False, [], argparse.SUPPRESS) \
                or not action.option_strings:
            return text
        return f"{text} (default: {default})"


def _verbosity_args(p: argparse.ArgumentParser, default) -> None:
    g = p.add_mutually_exclusive_group()
    g.add_argument("-q", "--quiet", action="store_const", const="quiet", dest="verbosity",
                   default=default, help="only warnings and errors on the terminal")
    g.add_argument("-v", "--verbose", action="store_const", const="verbose",
                   dest="verbosity", default=default,
                   help="also the FreeFEM programs' solver counters (always in run.log)")


def terminate_on_sigterm() -> None:
    """Turn SIGTERM into SystemExit, so a running FreeFEM program is killed with us.

    FreeFEM runs in its own process group (a Ctrl-C reaches Python only); without this a
    ``kill`` or a batch scheduler's time limit would leave it running.
    """
    import signal

    def _exit(signum, frame):
        raise SystemExit(128 + signum)

    signal.signal(signal.SIGTERM, _exit)


def main(argv: list[str] | None = None) -> int:
    """Entry point; returns the exit code (2 for a bad configuration or a run directory that
    cannot be used as asked, 1 for a failure)."""
    terminate_on_sigterm()
    global _verbosity
    args = make_parser().parse_args(argv)
    _verbosity = VERBOSITY[args.verbosity]
    try:
        return args.func(args)
    except (ConfigError, RunDirError) as exc:
        print(f"cemgran: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("cemgran: interrupted", file=sys.stderr)
        return 130
    except Exception as exc:  # noqa: BLE001 - a failure is reported, not a traceback dump
        if os.environ.get("CEMGRAN_TRACEBACK"):
            raise
        print(f"cemgran: {type(exc).__name__}: {exc}\n(set CEMGRAN_TRACEBACK=1 for the "
              "traceback)", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
