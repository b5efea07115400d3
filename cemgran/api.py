"""The documented entry points for scripts and notebooks.

::

    import cemgran

    cfg = cemgran.configure("small", **{"packing.seed": 3})     # a validated configuration
    run = cemgran.run(cfg, "runs/s3")                         # every stage not up to date
    run.curve["stress"], run.states, run.summary["M0_GPa"]    # what the run holds
    st = run.stream("e0.0040", 1.5, "y")                       # an obspy Stream of a probe
    r = cemgran.measure_pair(run.stream("initial", 1.5, "y", summed=True)[0],
                             st[0])                            # dv/v of two records
    fig = cemgran.plot_curve(run)                              # σ and d_ave against ε

Nothing here picks a matplotlib backend: figures are drawn on the ``ax`` given, or on a new
:class:`matplotlib.figure.Figure`, and returned, so a notebook shows them inline.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from .config import RunConfig, load_config, validate, with_value

__all__ = ["Run", "configure", "measure_pair", "open_run", "plot_curve", "plot_velocity",
           "run", "run_stage"]


def configure(preset: str | None = None, file: str | Path | None = None,
           **overrides: Any) -> RunConfig:
    """A validated configuration: a preset, a TOML file, then ``dotted.key=value`` overrides.

    Parameters
    ----------
    preset : str, optional
        ``small`` (the default), ``paper``, ``paper-x`` or ``block``.
    file : path-like, optional
        A TOML file (any subset of keys).
    **overrides
        Keys as in the TOML file, dotted: ``configure("small", **{"packing.seed": 3})``.

    Raises
    ------
    ConfigError
        Naming the key, its value and the allowed range.
    """
    cfg = load_config(preset, file)
    for key, value in overrides.items():
        cfg = with_value(cfg, key, value)
    return validate(cfg)


def run(cfg: RunConfig, out: str | Path, jobs: int = 1, resume: bool = False,
        stages: tuple[str, ...] | None = None, verbosity: int = 1,
        force: bool = False) -> Run:
    """Run every stage of ``cfg`` in ``out`` that is not up to date, and open the run.

    As ``cemgran run``: the directory is locked while it is written, and a directory of
    another configuration is refused unless ``force`` moves its files aside.

    Parameters
    ----------
    cfg : RunConfig
    out : path-like
        The run directory.
    jobs : int
        Probes run side by side (one FreeFEM process each).
    resume : bool
        Continue an interrupted loading from its last checkpoint.
    stages : tuple of str, optional
        Only these stages (``pack``, ``mesh``, ``load``, ``probe``, ``measure``, ``report``).
    verbosity : int
        0 quiet, 1 a bar or a line per stage, 2 the solver counters too.
    force : bool
        Move aside the results of another configuration found in ``out``.
    """
    from .pipeline import run_pipeline
    from .progress import Reporter
    from .rundir import RunLock, claim

    out = Path(out)
    with RunLock(out):
        claim(out, cfg, force=force)
        with Reporter(out / "run.log", verbosity=verbosity) as rep:
            run_pipeline(cfg, out, jobs=jobs, resume=resume, stages=stages, reporter=rep)
    return Run(out)


def run_stage(stage: str, cfg: RunConfig, out: str | Path, **kwargs: Any) -> Path | list:
    """Run one stage's function by hand, without the cache (what ``cemgran pack``,
    ``mesh``, ``load``, ``probe`` do); the run directory is locked meanwhile.

    Returns what the stage returns (the file, or the probe files, it wrote).
    """
    from .pipeline import STAGE_NAMES, _stage_function
    from .rundir import RunLock

    if stage not in STAGE_NAMES:
        raise ValueError(f"stage {stage!r} is not one of {', '.join(STAGE_NAMES)}")
    with RunLock(out):
        return _stage_function(stage)(cfg, Path(out), **kwargs)


@dataclass
class Run:
    """A run directory, read on demand (nothing is locked: reading is always allowed).

    Attributes
    ----------
    path : Path
    """

    path: Path

    def __post_init__(self) -> None:
        from .rundir import require_run

        self.path = Path(self.path)
        self.config = require_run(self.path)

    @property
    def curve(self) -> dict[str, Any]:
        """The loading curve: ``strain``, ``stress`` (MPa, tension > 0 as every stress of the
        files), ``sigma_macro`` (the paper's F/L, MPa, compression > 0), ``d_ave`` … as
        numpy arrays (``loading.h5``'s ``curve`` group)."""
        import h5py

        with h5py.File(self._need("loading.h5", "load"), "r") as f:
            from .store import macro_stress

            return {**{k: f["curve"][k][()] for k in f["curve"]},
                    "sigma_macro": macro_stress(f)}

    @property
    def states(self) -> list[str]:
        """The names of the stored states (``initial``, ``e0.0040`` …), by strain."""
        import h5py

        with h5py.File(self._need("loading.h5", "load"), "r") as f:
            names = list(f["states"]) if "states" in f else []
        return sorted(names, key=lambda n: 0.0 if n == "initial" else float(n[1:]))

    @property
    def probes(self) -> list[dict]:
        """One dict per ``probe.h5``: ``path``, ``state``, ``frequency_MHz``, ``direction``."""
        from .measure import discover_probes

        return [{k: p[k] for k in ("path", "state", "frequency_MHz", "direction") if k in p}
                for p in discover_probes(self.path)]

    def stream(self, state: str, frequency_MHz: float, direction: str = "y",
               summed: bool = False):
        """The records of one probe as an obspy Stream (one Trace per receiver, or the
        summed trace), real time base (:mod:`cemgran.traces`)."""
        from .probing import probe_dir
        from .traces import read_stream

        path = probe_dir(self.path, state, frequency_MHz, direction) / "probe.h5"
        if not path.is_file():
            have = ", ".join(f"{p['state']}-{p['frequency_MHz']:g}-{p['direction']}"
                             for p in self.probes) or "none"
            raise FileNotFoundError(f"{path} is missing; the run's probes: {have}")
        return read_stream(path, summed=summed)

    @property
    def analysis(self) -> dict:
        """``analysis.json``: velocities, d_macro, doublet and anisotropy tables."""
        return json.loads(self._need("analysis.json", "measure").read_text())

    @property
    def summary(self) -> dict:
        """``report/summary.json``: the values compared with the paper."""
        return json.loads(self._need("report/summary.json", "report").read_text())

    def _need(self, name: str, stage: str) -> Path:
        path = self.path / name
        if not path.is_file():
            raise FileNotFoundError(f"{path} is missing: the {stage} stage has not run "
                                    f"(cemgran run --out {self.path})")
        return path


def open_run(path: str | Path) -> Run:
    """The run in directory ``path`` (an error if it is not a cemgran run)."""
    return Run(Path(path))


def measure_pair(ref, cur, method: str = "stretching", **params: Any):
    """dv/v between two obspy Traces (:func:`cemgran.dvv.measure_pair`)."""
    from .dvv import measure_pair as _measure_pair

    return _measure_pair(ref, cur, method=method, **params)


def _axes(ax):
    if ax is not None:
        return ax.figure, ax
    from matplotlib.figure import Figure

    fig = Figure(figsize=(6, 4), layout="constrained")
    return fig, fig.add_subplot()


def plot_curve(run: Run, ax=None):
    """σ_macro (MPa) and d_ave (%) against ε_macro (%) of a run; returns the figure."""
    fig, ax = _axes(ax)
    c = run.curve
    (line,) = ax.plot(100 * c["strain"], c["sigma_macro"], color="k", label="σ_macro")
    ax.set_xlabel("ε_macro (%)")
    ax.set_ylabel("σ_macro (MPa)")
    right = ax.twinx()
    (dline,) = right.plot(100 * c["strain"], 100 * c["d_ave"], color="tab:red",
                          label="d_ave")
    right.set_ylabel("d_ave (%)", color="tab:red")
    ax.legend(handles=[line, dline], loc="lower right")
    return fig


def plot_velocity(run: Run, ax=None):
    """V (m/s) by time of flight against ε_macro (%), with its spread over the receivers as
    error bars (V·σ_t/t); the analysis' own frequency and direction. Returns the figure."""
    from .figures.dvv import velocity_spread_mps

    fig, ax = _axes(ax)
    a = run.analysis
    rows = sorted(a["states"], key=lambda r: r["strain"])
    v = [r["V_mps"] for r in rows]
    ax.errorbar([100 * r["strain"] for r in rows], v, yerr=velocity_spread_mps(rows),
                fmt="o-", capsize=3,
                label=f"{a['tof_frequency_MHz']:g} MHz along {a['direction']}")
    ax.set_xlabel("ε_macro (%)")
    ax.set_ylabel("V (m/s)")
    ax.legend()
    return fig
