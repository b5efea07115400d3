"""The paper's figures made again from a run directory (used by :mod:`cemgran.report`).

Every maker takes ``(cfg, run_dir, analysis, report_dir)``, draws its figures with the
functions of :mod:`cemgran.figures` and writes each into ``report_dir``
(:func:`~cemgran.figures.save_figure`, a PNG and a PDF beside it); it returns the PNG
paths, or an empty list when the run has no data for that figure (e.g. Figure 16 without
probes along both axes). A missing input file raises FileNotFoundError, which the report
lists with its reason. These are the only writers of the paper's figures of a run.
"""

from __future__ import annotations

import math
from pathlib import Path

from ..config import RunConfig
from ..cycles import loading_rows
from ..store import require_file
from . import save_figure


def _probes(run_dir: Path, frequency: float | None = None, direction: str | None = None
            ) -> list[dict]:
    """The run's probes along ``direction`` at ``frequency`` (None: any), in loading order."""
    from ..measure import discover_probes, select_probes

    return select_probes(discover_probes(run_dir), direction, frequency)


def _top_frequency_probes(cfg: RunConfig, run_dir: Path) -> list[dict]:
    """Probes along the loading axis at the highest probed frequency, in loading order."""
    ps = _probes(run_dir, direction=cfg.loading.axis)
    if not ps:
        return []
    f = max(p["frequency_MHz"] for p in ps)
    return [p for p in ps if math.isclose(p["frequency_MHz"], f)]


def fig2(cfg: RunConfig, run_dir: Path, analysis: dict, rdir: Path) -> list[Path]:
    """Figure 2: geometric statistics of the packing."""
    if cfg.packing.kind == "block":
        return []
    from ..packing import read_packing
    from .packing import plot_packing_stats

    pk = read_packing(require_file(run_dir / "packing.h5", "cemgran pack"))
    return [save_figure(plot_packing_stats(pk), rdir / "fig02_packing.png")]


def fig3_8(cfg: RunConfig, run_dir: Path, analysis: dict, rdir: Path) -> list[Path]:
    """Figures 3 and 8: the loading and the wave meshes (a zoom on the lower-left corner).

    With ``probe.mesh_source = "state"`` the waves run on the states' own loading meshes,
    and Figure 8 shows the initial state's."""
    from ..probing import state_input
    from .packing import plot_mesh

    side = min(cfg.cell.width, cfg.cell.height)
    window = (0.0, side / 2, 0.0, side / 4) if cfg.packing.kind == "disks" else None
    loading = run_dir / "mesh" / "loading.msh"
    if cfg.probe.mesh_source == "state":
        wave = (state_input(cfg, run_dir, "initial", "state").mesh_file,
                "wave mesh: the states' own loading meshes (initial state)")
    else:
        wave = (run_dir / "mesh" / "wave.msh", "wave mesh")
    out = []
    for fig, name, (msh, title) in (("fig03", "loading", (loading, "loading mesh")),
                                    ("fig08", "wave", wave)):
        out.append(save_figure(plot_mesh(require_file(msh, "cemgran mesh"), window=window,
                                         title=title), rdir / f"{fig}_{name}_mesh.png"))
    return out


def fig4_5_6(cfg: RunConfig, run_dir: Path, analysis: dict, rdir: Path) -> list[Path]:
    """Figures 4, 5, 6: stress-strain with d_ave, stress maps, damage map (last state)."""
    from .loading import fig4_stress_strain, fig5_stress_maps, fig6_damage_map

    h5 = require_file(run_dir / "loading.h5", "cemgran load")
    out = [save_figure(fig4_stress_strain(h5), rdir / "fig04_stress_strain.png")]
    if _has_states(h5):
        out += [save_figure(fig5_stress_maps(h5), rdir / "fig05_stress_maps.png"),
                save_figure(fig6_damage_map(h5), rdir / "fig06_damage.png")]
    return out


def _has_states(h5: Path) -> bool:
    import h5py

    with h5py.File(h5, "r") as f:
        return "states" in f and len(f["states"]) > 0


def fig15(cfg: RunConfig, run_dir: Path, analysis: dict, rdir: Path) -> list[Path]:
    """Figure 15: damage against bond angle per state (c) and x-/y-bond damage (d).

    The maps of panels (a, b) are Figures 5 and 6 of the same run (its last state).
    """
    import h5py

    from .loading import fig15_damage_anisotropy

    h5 = require_file(run_dir / "loading.h5", "cemgran load")
    pk = run_dir / "packing.h5"
    if cfg.packing.kind == "block" or not pk.is_file():
        return []
    with h5py.File(pk, "r") as f:
        angles = f["bonds/angle"][()]
    with h5py.File(h5, "r") as f:
        if "states" not in f:
            return []
        states = sorted(((float(g.attrs["strain"]), g["bond_damage"][()])
                         for g in f["states"].values() if "bond_damage" in g),
                        key=lambda s: s[0])
        on = loading_rows(f["curve"])         # the monotonic loading, not the cycles
        strain_curve, area_curve = f["curve/strain"][()][on], f["curve/area"][()][on]
    states = [s for s in states if s[0] > 0]
    if not states:
        return []
    fig = fig15_damage_anisotropy(angles, states, strain_curve, area_curve, cfg.loading.axis)
    return [save_figure(fig, rdir / "fig15_damage_anisotropy.png")]


def fig9(cfg: RunConfig, run_dir: Path, analysis: dict, rdir: Path) -> list[Path]:
    """Figure 9: normal-stress snapshots, undamaged vs the most damaged state, per frequency."""
    import h5py

    from ..measure import select_probes

    along = _probes(run_dir, direction=cfg.loading.axis)
    rows = []
    for f in sorted({p["frequency_MHz"] for p in along}):
        ps = select_probes(along, frequency=f)
        with_snaps = []
        for p in ps:
            with h5py.File(p["path"], "r") as h:
                if "snapshots" in h and len(h["snapshots"]):
                    with_snaps.append(p["path"])
        if len(with_snaps) >= 2:
            rows.append([with_snaps[0], with_snaps[-1]])
        elif with_snaps:
            rows.append(with_snaps)
    if not rows:
        return []
    from .probing import plot_snapshots

    return [save_figure(plot_snapshots(rows), rdir / "fig09_snapshots.png")]


def fig10(cfg: RunConfig, run_dir: Path, analysis: dict, rdir: Path) -> list[Path]:
    """Figure 10: receiver gather and summed trace, undamaged state, highest frequency."""
    chosen = _top_frequency_probes(cfg, run_dir)
    if not chosen:
        return []
    from .probing import plot_gather

    return [save_figure(plot_gather(chosen[0]["path"]), rdir / "fig10_gather.png")]


def fig11(cfg: RunConfig, run_dir: Path, analysis: dict, rdir: Path) -> list[Path]:
    """Figure 11: one receiver's trace for several states, highest frequency."""
    chosen = _top_frequency_probes(cfg, run_dir)
    if len(chosen) < 2:
        return []
    # The paper shows four states: the reference and three along the loading.
    if len(chosen) > 4:
        idx = sorted({0, len(chosen) // 3, (2 * len(chosen)) // 3, len(chosen) - 1})
        chosen = [chosen[i] for i in idx]
    from .probing import plot_receiver_states

    fig = plot_receiver_states([p["path"] for p in chosen])
    return [save_figure(fig, rdir / "fig11_receiver.png")]


def _column(rows: list[dict], key: str) -> list[float]:
    return [float("nan") if r.get(key) is None else r[key] for r in rows]


def fig12_13(cfg: RunConfig, run_dir: Path, analysis: dict, rdir: Path) -> list[Path]:
    """Figures 12 and 13: V, with its spread over the receivers as error bars, and d_macro
    against strain (lowest frequency, time of flight)."""
    rows = analysis.get("states", [])
    if len(rows) < 2:
        return []
    from ..measure import reference_velocities
    from .dvv import fig12_velocity, fig13_d_macro, velocity_spread_mps

    strain = _column(rows, "strain")
    f = analysis.get("tof_frequency_MHz")
    meshes = [r.get("wave_mesh") for r in rows]
    fig = fig12_velocity(strain, _column(rows, "V_mps"), error_mps=velocity_spread_mps(rows),
                         frequency_MHz=f, wave_mesh=meshes,
                         references=reference_velocities(rows))
    out = [save_figure(fig, rdir / "fig12_velocity.png")]
    if all(r.get("d_macro") is not None for r in rows):
        fig = fig13_d_macro(strain, _column(rows, "d_macro"), d_ave=_column(rows, "d_ave"),
                            wave_mesh=meshes)
        out.append(save_figure(fig, rdir / "fig13_d_macro.png"))
    return out


def fig14(cfg: RunConfig, run_dir: Path, analysis: dict, rdir: Path) -> list[Path]:
    """Figure 14: doublet δl, δt and δv, with the time-of-flight dV/V of the same pulses
    (the doublet's frequency) beside it, as in the paper."""
    rows = analysis.get("doublet", [])
    if len(rows) < 2:
        return []
    from .dvv import fig14_doublet

    states = analysis.get("states_doublet_frequency") or analysis.get("states", [])
    dbl = [dict(r, index=i) for i, r in enumerate(rows)]
    tof = {"strain": _column(states, "strain")}
    fig = fig14_doublet(dbl, tof_stats=dict(tof, dv=_column(states, "dV_over_V_stats")),
                        tof_summed=dict(tof, dv=_column(states, "dV_over_V")))
    return [save_figure(fig, rdir / "fig14_doublet.png")]


def fig16(cfg: RunConfig, run_dir: Path, analysis: dict, rdir: Path) -> list[Path]:
    """Figure 16: dVx/Vx and dVy/Vy against strain (compression along x)."""
    rows = analysis.get("anisotropy", [])
    if len(rows) < 2 or rows[0].get("dVx_over_Vx") is None:
        return []
    from .dvv import fig16_anisotropy

    fig = fig16_anisotropy(_column(rows, "strain"), _column(rows, "dVx_over_Vx"),
                           _column(rows, "dVy_over_Vy"),
                           wave_mesh_x=[r.get("wave_mesh_x") for r in rows],
                           wave_mesh_y=[r.get("wave_mesh_y") for r in rows])
    return [save_figure(fig, rdir / "fig16_anisotropy.png")]


def fig_cycles(cfg: RunConfig, run_dir: Path, analysis: dict, rdir: Path) -> list[Path]:
    """The unload-reload cycles (beyond the paper, ``docs/cycles.md``): σ–ε with the cycles
    and their unloading moduli, and d_static, d_macro, d_ave against the strain."""
    h5 = run_dir / "loading.h5"
    if not cfg.loading.cycles or not h5.is_file():
        return []
    from ..cycles import cycle_branches, cycle_table, read_cycle_curve
    from .cycles import plot_cycle_curve, plot_cycle_damage

    c = read_cycle_curve(h5)
    branches = cycle_branches(c["strain"], c["stress"], c["branch"], c["cycle"], c["d_ave"])
    rows = cycle_table(branches, float(c["M0_MPa"]), analysis.get("states", []))
    if not rows:
        return []
    on = c["branch"] == 0
    curve = plot_cycle_curve(c["strain"], c["stress"], c["branch"], c["cycle"], table=rows)
    damage = plot_cycle_damage(rows, d_ave_curve=(c["strain"][on], c["d_ave"][on]))
    return [save_figure(curve, rdir / "fig_cycles_stress_strain.png"),
            save_figure(damage, rdir / "fig_cycles_damage.png")]


MAKERS = {
    "Figure 2 (packing statistics)": fig2,
    "Figures 3 and 8 (meshes)": fig3_8,
    "Figures 4, 5, 6 (loading curve, stress and damage maps)": fig4_5_6,
    "Figure 15 (damage anisotropy)": fig15,
    "Figure 9 (stress snapshots)": fig9,
    "Figure 10 (receiver gather)": fig10,
    "Figure 11 (one receiver, several states)": fig11,
    "Figures 12 and 13 (velocity, d_macro)": fig12_13,
    "Figure 14 (doublet)": fig14,
    "Figure 16 (anisotropy of the velocity)": fig16,
}


def shear(cfg: RunConfig, run_dir: Path, analysis: dict, rdir: Path) -> list[Path]:
    """Vp/Vs and the shear damage of the S probes (beyond the paper, docs/shear-waves.md)."""
    from .shear import shear_figures

    return shear_figures(cfg, run_dir, analysis, rdir)


# The figures beyond the paper, made only for the runs that have their data (a run
# without cycles or S probes does not list them as "not made"): S probes are asked for by
# probe.polarisations or added by `cemgran probe --polarisation S`.
OPTIONAL_MAKERS = {
    "Unload-reload cycles (static against dynamic damage)":
        (lambda cfg, run_dir: bool(cfg.loading.cycles), fig_cycles),
    "Shear waves (Vp/Vs, shear damage)":
        (lambda cfg, run_dir: "S" in cfg.probe.polarisations
         or any(Path(run_dir).glob("probes/*-S/probe.h5")), shear),
}


def makers_for(cfg: RunConfig, run_dir: str | Path = ".") -> dict:
    """The figure makers of a run: the paper's figures, and those beyond it it has data
    for."""
    return {**MAKERS, **{name: maker for name, (wanted, maker) in OPTIONAL_MAKERS.items()
                         if wanted(cfg, run_dir)}}
