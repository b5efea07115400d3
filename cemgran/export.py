"""The export stage: a run's results in the formats obspy, pyasdf and ParaView open directly.

``cemgran export RUN_DIR --format F`` reads a finished run (it takes no lock and changes
nothing but its output directory ``OUT/F/``, ``OUT`` being ``RUN_DIR/export/`` by default)
and writes there:

``mseed``
    ``<probe>.mseed`` per probe (``probes/<state>-<f>-<dir>``): its receivers' traces, or
    the summed trace, float64 samples on the **rescaled time base** of
    :func:`cemgran.traces.write_mseed_rescaled`: one file second is one real microsecond
    (25 MHz is written as 25 Hz). The sidecar ``<probe>.mseed.json`` records the scale and
    the exact rates; :func:`cemgran.traces.read_stream` puts them back.
``sac``
    ``<probe>/<trace id>.sac``, one file per trace (SAC holds one), same time base, the
    scale also in the SAC header (``user0`` = real seconds per file second, ``kuser0 =
    "TSCALE"``) and a sidecar ``<file>.json`` per file.
``asdf``
    ``<probe>.h5``, a real ASDF file (pyasdf) in real seconds and Hz, with the run's
    provenance as auxiliary data (:func:`cemgran.traces.write_asdf`).
``vtu``
    ``states.pvd``: the loading states as one ParaView time series (time = the state's
    macroscopic strain, a fraction), one binary ``states/<name>.vtu`` each
    (:func:`write_state_vtu`); and ``snapshots/<probe>.pvd`` for every probe that stored
    wave snapshots (time in µs, :func:`write_snapshot_series`).

Every export also writes ``OUT/F/export.json``: the files, the time base, the run's
``config.toml`` and the exporter's provenance. Stress is tension positive in every file
(``cemgran.store.STRESS_SIGN``).

The VTU and ``.pvd`` files are :mod:`cemgran.vtu`'s (how the fields sit on the mesh).
"""

from __future__ import annotations

import json
import os
from pathlib import Path

from .store import STRESS_SIGN, atomic_write_text
from .vtu import write_loading_series, write_snapshot_series, write_state_vtu

__all__ = ["FORMATS", "RECEIVERS", "export_run"]

FORMATS = ("mseed", "sac", "asdf", "vtu")
RECEIVERS = ("all", "summed")
# One file second is one real microsecond on the MiniSEED and SAC time base.
TIME_SCALE = 1e-6


# ----------------------------------------------------------------------------- the stage


def _states_from_h5(loading_h5: Path, state: str | None) -> list[tuple[str, float, dict]]:
    import h5py

    with h5py.File(loading_h5, "r") as f:
        sg = f.get("states")
        names = sorted(sg) if sg is not None else []
        if state is not None:
            if state not in names:
                raise ValueError(f"state = {state!r} is not in {loading_h5}; stored: {names}")
            names = [state]
        out = []    # states/<name>/stress is tension positive in files of every version
        for n in names:
            g = sg[n]
            arrays = {k: g[k][()] for k in ("vertices", "triangles", "region", "damage",
                                            "eps_p", "stress")}
            out.append((n, float(g.attrs["strain"]), arrays))
    return sorted(out, key=lambda r: r[1])


def _export_vtu(run_dir: Path, out: Path, state: str | None, probes: list[dict]) -> list[Path]:
    written: list[Path] = []
    loading_h5 = run_dir / "loading.h5"
    if loading_h5.is_file():
        series = []
        for name, strain, a in _states_from_h5(loading_h5, state):
            p = write_state_vtu(out / "states" / f"{name}.vtu", a["vertices"], a["triangles"],
                                a["region"], a["damage"], a["eps_p"], a["stress"])
            series.append((strain, p))
            written.append(p)
        if series:
            written.append(write_loading_series(out / "states.pvd", series))
    from .probing import read_freefem_mesh, read_probe, snapshot_component

    for pr in probes:
        data = read_probe(pr["path"])
        mesh = Path(pr["path"]).parent / "wave_mesh.msh"
        if data.get("snapshots") and mesh.is_file():
            written.append(write_snapshot_series(
                out / "snapshots", data["snapshots"], *read_freefem_mesh(mesh),
                name=Path(pr["path"]).parent.name,
                component=snapshot_component(pr["direction"], pr.get("polarisation", "P"))))
    return written


def _export_traces(fmt: str, out: Path, probes: list[dict], receivers: str) -> list[Path]:
    from obspy import Stream

    from . import traces

    written: list[Path] = []
    for pr in probes:
        name = Path(pr["path"]).parent.name
        st = (Stream([traces.summed_trace(pr["path"])]) if receivers == "summed"
              else traces.probe_to_stream(pr["path"]))
        if fmt == "mseed":
            written.append(traces.write_mseed_rescaled(st, out / f"{name}.mseed", TIME_SCALE))
        elif fmt == "sac":
            written += traces.write_sac_rescaled(st, out / name, TIME_SCALE)
        else:
            from .probing import read_probe

            prov = {k: str(v) for k, v in read_probe(pr["path"])["attrs"].items()}
            written.append(traces.write_asdf(st, out / f"{name}.h5", prov))
    return written


def export_run(run_dir: str | Path, fmt: str, state: str | None = None,
               receivers: str | None = None, out: str | Path | None = None) -> list[Path]:
    """Export a run's probes or loading states (module docstring); returns the files.

    Parameters
    ----------
    run_dir : path-like
        A cemgran run directory (with its ``config.toml``).
    fmt : {"mseed", "sac", "asdf", "vtu"}
    state : str, optional
        Only this state (``initial``, ``e0.0040``...); default all.
    receivers : {"all", "summed"}, optional
        The traces of a probe: every receiver, or the summed trace (the large transducer).
        Default ``"all"``; not for ``vtu``.
    out : path-like, optional
        Output directory; default ``RUN_DIR/export``.

    Raises
    ------
    cemgran.rundir.RunDirError
        ``run_dir`` is not a run (nothing is created).
    ValueError
        A bad format, receivers or state, or nothing to export.
    """
    from .measure import discover_probes
    from .rundir import require_run
    from .store import provenance

    run_dir = Path(run_dir)
    require_run(run_dir)
    if fmt not in FORMATS:
        raise ValueError(f"format = {fmt!r} is invalid; allowed: {', '.join(FORMATS)}")
    if fmt == "vtu" and receivers is not None:
        raise ValueError(f"receivers = {receivers!r} does not apply to the vtu format (it "
                         "exports meshes, not traces)")
    receivers = receivers or "all"
    if receivers not in RECEIVERS:
        raise ValueError(f"receivers = {receivers!r} is invalid; allowed: "
                         f"{', '.join(RECEIVERS)}")
    probes = [p for p in discover_probes(run_dir) if state is None or p["state"] == state]
    if fmt != "vtu" and not probes:
        what = f"of state {state!r} " if state is not None else ""
        raise ValueError(f"{run_dir} holds no probe {what}to export (probes/*/probe.h5): run "
                         "`cemgran probe` first")
    out = (Path(out) if out is not None else run_dir / "export") / fmt
    if fmt == "vtu":
        files = _export_vtu(run_dir, out, state, probes)
        if not files:
            raise ValueError(f"{run_dir} holds no loading state to export (loading.h5): run "
                             "`cemgran load` first")
    else:
        files = _export_traces(fmt, out, probes, receivers)
    config = (run_dir / "config.toml").read_text()
    manifest = {
        "run_dir": str(run_dir.resolve()), "format": fmt, "state": state,
        "receivers": receivers if fmt != "vtu" else None,
        "files": [os.path.relpath(p, out) for p in files],
        "stress_sign": STRESS_SIGN,
        "time_base": {"mseed": "rescaled: one file second = one real microsecond "
                               f"(time_scale {TIME_SCALE:g} s per file second); sidecar "
                               "<file>.json", "sac": "rescaled as mseed; SAC user0 = "
                               "time_scale, kuser0 = TSCALE; sidecar <file>.json",
                      "asdf": "real seconds and Hz",
                      "vtu": "states.pvd: macroscopic strain (fraction); snapshots/*.pvd: "
                             "microseconds"}[fmt],
        "config_toml": config, "exported_by": provenance()}
    atomic_write_text(out / "export.json", json.dumps(manifest, indent=1, default=str))
    return files
